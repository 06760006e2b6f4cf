"""The core (`pip install -e .`) works without the optional packages.

Optional packages are made unimportable in a subprocess (a stub on PYTHONPATH that raises
``ModuleNotFoundError``, as Python does for an absent package), then every module of ``endoufm`` is
imported and every command-line script's ``--help`` runs; the SAM mask generator must then fail with one
clear line naming the install command.
"""

import glob
import os
import subprocess
import sys
import textwrap

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# every package of the optional extras ([sam], [dev]) that is not also a core dependency
OPTIONAL = ["segment_anything", "pytest", "ruff"]
SCRIPTS = sorted(["train.py", "evaluate_depth.py", "evaluate_pose.py"]
                 + [os.path.relpath(p, ROOT) for p in glob.glob(os.path.join(ROOT, "scripts", "*.py"))]
                 + [os.path.relpath(p, ROOT) for p in glob.glob(os.path.join(ROOT, "benchmarks", "*.py"))])


def _blocked_env(tmp_path):
    stubs = tmp_path / "stubs"
    for name in OPTIONAL:
        pkg = stubs / name
        pkg.mkdir(parents=True)
        (pkg / "__init__.py").write_text(
            f"raise ModuleNotFoundError(\"No module named '{name}'\", name={name!r})\n")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(stubs), ROOT] + [p for p in [env.get("PYTHONPATH")] if p])
    env["OMP_NUM_THREADS"] = "1"
    return env


def _run(code, env, cwd=ROOT, timeout=600):
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout)


def test_the_stub_really_blocks(tmp_path):
    env = _blocked_env(tmp_path)
    out = _run("import segment_anything", env)
    assert out.returncode != 0 and "No module named 'segment_anything'" in out.stderr


def test_every_module_and_every_script_help_without_optional_packages(tmp_path):
    env = _blocked_env(tmp_path)
    code = f"""
        import importlib, pkgutil, runpy, sys
        import endoufm
        failed = []
        for m in pkgutil.walk_packages(endoufm.__path__, "endoufm."):
            try:
                importlib.import_module(m.name)
            except Exception as exc:
                failed.append(f"import {{m.name}}: {{type(exc).__name__}}: {{exc}}")
        for script in {SCRIPTS!r}:
            sys.argv = [script, "--help"]
            try:
                runpy.run_path(script, run_name="__main__")
                failed.append(f"{{script}} --help did not exit")
            except SystemExit as exc:
                if exc.code not in (0, None):
                    failed.append(f"{{script}} --help exited {{exc.code}}")
            except Exception as exc:
                failed.append(f"{{script}} --help: {{type(exc).__name__}}: {{exc}}")
        print("\\n".join(failed))
        sys.exit(1 if failed else 0)
    """
    out = _run(code, env)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert len(SCRIPTS) >= 15  # train/evaluate + scripts/ + benchmarks/


def test_sam_masks_without_segment_anything_is_one_clear_line(tmp_path):
    env = _blocked_env(tmp_path)
    out = subprocess.run([sys.executable, "scripts/generate_masks.py", "--data_path", str(tmp_path / "nodata"),
                          "--checkpoint", str(tmp_path / "medsam_vit_b.pth")],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode != 0
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, out.stderr
    assert lines[0].startswith("error:") and 'pip install -e ".[sam]"' in lines[0]
    assert "Traceback" not in out.stderr
