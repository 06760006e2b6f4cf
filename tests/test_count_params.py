"""scripts/count_params.py: the paper's depth-network size (Table 1) and the JSON format."""

import importlib.util
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "scripts", "count_params.py")


def _load_script():
    spec = importlib.util.spec_from_file_location("count_params", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_scared_depth_network_is_99_10_m_total_1_67_m_trainable(tmp_path, capsys):
    out = tmp_path / "counts.json"
    counts = _load_script().main(["--config", os.path.join(ROOT, "configs", "endoufm_scared.yaml"),
                                  "--networks", "depth", "--output_json", str(out)])
    expected = {"depth": {"total": 99_096_368, "trainable": 1_671_696}}
    assert counts == expected
    assert json.loads(out.read_text()) == expected
    table = capsys.readouterr().out
    assert "99,096,368" in table and "1,671,696" in table and "99.10" in table and "1.67" in table


def test_option_override_changes_the_count(tmp_path):
    # LoRA instead of RVLoRA: the frozen u, v (46,176) disappear, the trainable count stays
    counts = _load_script().main(["--config", os.path.join(ROOT, "configs", "endoufm_scared.yaml"),
                                  "--networks", "depth", "--depth_adapter", "lora"])
    assert counts["depth"] == {"total": 99_096_368 - 46_176, "trainable": 1_671_696}


def test_all_four_networks_from_the_command_line(tmp_path):
    out = tmp_path / "tiny.json"
    proc = subprocess.run([sys.executable, SCRIPT, "--config", os.path.join(ROOT, "configs", "tiny.yaml"),
                           "--output_json", str(out)], capture_output=True, text=True, cwd=str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    counts = json.loads(out.read_text())
    assert list(counts) == ["depth", "decomposition", "pose", "adjust"]
    for name, c in counts.items():
        assert set(c) == {"total", "trainable"} and 0 < c["trainable"] <= c["total"], name
        assert name in proc.stdout
