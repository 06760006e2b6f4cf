#!/usr/bin/env python
"""The paper's ablations in miniature: each row trains ``configs/tiny_standin.yaml`` (the paper's regime on the
shipped stand-ins, docs/standin.md) with the row's overlay on one SCARED-layout dataset, for every seed, and
evaluates the last and the val-selected weights (median-scaled AbsRel on the test split), beside the zero-shot
stand-in; it records each run's trainable parameter count and time. docs/experiments.md ("The paper's tables in
miniature") has the table this wrote and how to read it.

    python scripts/demo.py --out demo --steps 1      # once: the demo's data (or any SCARED-layout folder)
    python benchmarks/ablations_miniature.py --data demo/data --seeds 1 2 \\
        --output_json ablations_miniature.json [--rows endoufm lora rank2 ...] [--num_threads 2] \\
        [--table_md table.md]
    python benchmarks/ablations_miniature.py --data demo/data --output_json ablations_miniature.json \\
        --rows none --table_md table.md [--also_json other.json]   # the table of the runs already there

Rows (``ROWS``): the PEFT method of the depth ViT (frozen = no adapter, LoRA, VeRA, DV-LoRA, RVLoRA = EndoUFM),
the rank (2 / 4 / 8), Res-DSC off, L_mes off, the random decomposition encoder instead of the MedSAM stand-in,
and full fine-tuning of the depth ViT and DPT. The overlays are the paper ablations' own (``configs/ablations/``)
where one exists; DV-LoRA runs EndoDAC's switch (``--dvlora_train_vectors true``: the overlay alone is the authors'
trainer, whose u, v never train, so that row would be RVLoRA's network exactly), scaled as the run is (a third of
the steps, EndoDAC's 20,000 of ~57,000).
Heavy (minutes per run on 2 CPU cores): a benchmark, not a test. Results are appended run by run to
``--output_json`` (a rerun skips the runs already there); a file measured on other data (its split folder's
fingerprint, ``data_sha256``), of another config (``config_sha256``: ``CONFIG``'s settings, the rows' overlays
and the stand-in files they name), on another CPU (``cpu``: the same run ends a few per cent apart on another one), at another schedule or
with another ``--num_threads`` is refused; ``--also_json`` pools such files in one table.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import time
from typing import Dict, List, Optional

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from endoufm.io.atomic import write_json, write_text  # noqa: E402

CONFIG = "configs/tiny_standin.yaml"


def _overlay(name: str) -> List[str]:
    return ["--config", f"configs/ablations/{name}.yaml"]


def rows(steps: int) -> Dict[str, List[str]]:
    """Row name → the train.py options added to ``CONFIG``."""
    return {
        "endoufm": [],                                             # RVLoRA r4 + Res-DSC + MedSAM stand-in + L_mes
        "frozen": ["--depth_adapter", "none"],                     # PEFT: none (the ViT frozen, Res-DSC kept)
        "lora": _overlay("lora"),
        "vera": _overlay("vera"),
        # EndoDAC's switch (u, v train after A, B), scaled to the run: the overlay alone is the authors' trainer,
        # where u, v never train and the row is RVLoRA's network exactly (configs/ablations/dvlora.yaml)
        "dvlora": _overlay("dvlora") + ["--dvlora_train_vectors", "true",
                                        "--dvlora_warmup_steps", str(max(1, steps // 3))],
        "rank2": _overlay("rank2"),
        "rank8": _overlay("rank8"),
        "no_res_dsc": ["--res_dsc_blocks"],
        "no_mes": _overlay("no_mes"),
        "random_decomposition_encoder": ["--medsam_ckpt", ""],    # the SAM ViT with random weights
        "full_finetuning": ["--train_depth_encoder", "true", "--train_dpt", "true", "--depth_adapter", "none"],
    }


ROW_TEXT = {
    "endoufm": "EndoUFM (RVLoRA r4 on the MLPs, Res-DSC, MedSAM stand-in, L_mes)",
    "frozen": "PEFT: none (ViT frozen, no adapter; Res-DSC and heads train)",
    "lora": "PEFT: LoRA", "vera": "PEFT: VeRA", "dvlora": "PEFT: DV-LoRA (u, v train after a third of the steps)",
    "rank2": "rank 2", "rank8": "rank 8",
    "no_res_dsc": "Res-DSC off", "no_mes": "L_mes off (λ_mes 0)",
    "random_decomposition_encoder": "random decomposition encoder (no MedSAM stand-in)",
    "full_finetuning": "full fine-tuning (ViT + DPT train, no adapter)",
}
"""What each row of ``rows`` changes, in the table's words."""


def markdown_table(results: dict) -> str:
    """The miniature table of a results JSON (rows in ``ROW_TEXT``'s order): per row the last AbsRel of each
    seed, their mean and sample standard deviation, the mean's ratio to EndoUFM's, on how many of the seeds both
    ran the row ended worse than EndoUFM did with the same seed (the same batches and draws: a paired
    comparison), the mean selected AbsRel, the trainable parameters and the seconds per run."""
    by_row: Dict[str, List[dict]] = {}
    for r in results["runs"]:
        by_row.setdefault(r["row"], []).append(r)
    seeds = sorted({r["seed"] for r in results["runs"]})
    ref = {r["seed"]: r["abs_rel_last"] for r in by_row.get("endoufm", [])}
    ref_mean = statistics.fmean(ref.values()) if ref else None
    head = ["row", *[f"last, seed {s}" for s in seeds], "last, mean ± sd", "× EndoUFM",
            "worse than EndoUFM (same seed)", "selected, mean", "trainable", "s / run"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    order = [n for n in ROW_TEXT if n in by_row] + [n for n in by_row if n not in ROW_TEXT]
    for name in order:
        runs = by_row[name]
        per_seed = {r["seed"]: r for r in runs}
        last = [r["abs_rel_last"] for r in runs]
        mean = statistics.fmean(last)
        sd = f" ± {statistics.stdev(last):.3f}" if len(last) > 1 else ""
        paired = [s for s in per_seed if s in ref]
        worse = ("—" if name == "endoufm" or not paired else
                 f"{sum(per_seed[s]['abs_rel_last'] > ref[s] for s in paired)} of {len(paired)}")
        cells = [ROW_TEXT.get(name, name), *[f"{per_seed[s]['abs_rel_last']:.3f}" if s in per_seed else "—"
                                             for s in seeds],
                 f"{mean:.3f}{sd}", f"{mean / ref_mean:.2f}" if ref_mean else "—", worse,
                 f"{statistics.fmean(r['abs_rel_selected'] for r in runs):.3f}",
                 f"{runs[0]['trainable_parameters']:,}", f"{statistics.fmean(r['train_seconds'] for r in runs):.0f}"]
        lines.append("| " + " | ".join(cells) + " |")
    sources = results.get("sources") or [{"zero_shot": results.get("zero_shot", {})}]
    for source in sources:
        zs = source["zero_shot"]
        if not zs:
            continue
        where = (f" (seeds {', '.join(map(str, source['seeds']))}: {source['file']}, {source['cpu']})"
                 if len(sources) > 1 else "")
        lines.append("")
        lines.append(f"Zero-shot stand-in on the same test frames{where}: AbsRel " + ", ".join(
            f"{v:.3f} ({k})" for k, v in zs.items()) + ".")
    return "\n".join(lines) + "\n"


def parse_args(argv=None) -> argparse.Namespace:
    from endoufm.options import new_parser
    from scripts.demo import RECIPES  # the demo's schedule (torch-free)

    demo = RECIPES["standin"]
    p = new_parser(__doc__)
    p.add_argument("--data", required=True, help="SCARED-layout dataset with splits/ (train, val, test, gt_depths)")
    p.add_argument("--steps", type=int, default=demo["steps"], help="training steps per run (default: the demo's)")
    p.add_argument("--lr_milestones", type=int, nargs="*", default=demo["lr_milestones"],
                   help="train.py's --lr_milestones (default: the demo's; none: the config's)")
    p.add_argument("--selection_metric", default=demo["selection_metric"],
                   help="train.py's --selection_metric (default: the demo's)")
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2], help="training seeds (train.py --seed)")
    p.add_argument("--rows", nargs="+", default=None, help="rows to run (default: all)")
    p.add_argument("--out", default="/tmp/ablations_miniature", help="folder for the run folders")
    p.add_argument("--num_threads", type=int, default=2)
    p.add_argument("--output_json", required=True, help="results, appended run by run (a rerun skips done runs)")
    p.add_argument("--table_md", default=None,
                   help="also write the markdown table of --output_json's runs here (with --rows none: no training)")
    p.add_argument("--also_json", nargs="+", default=[],
                   help="with --table_md: the table pools these results files' runs too (the same data, schedule "
                        "and threads, e.g. other seeds run on another CPU; each file's CPU is named)")
    return p.parse_args(argv)


def row_overlays() -> List[str]:
    """The overlay files (``configs/ablations/*.yaml``) the rows of :func:`rows` name, in order."""
    named = [argv[i + 1] for argv in rows(steps=1).values() for i, a in enumerate(argv) if a == "--config"]
    return list(dict.fromkeys(named))


def _hash_settings(h, config: str) -> None:
    """Add a YAML file's settings as written (comments and key order aside) and the bytes of every file its
    ``*_ckpt`` options name, resolved as ``train.py`` resolves them, to the hash ``h``."""
    import yaml

    from endoufm.io.checksum import sha256_of
    from endoufm.options.parser import CONFIG_PATH_SUFFIX, resolve_config_path

    with open(config) as f:
        settings = yaml.safe_load(f) or {}
    h.update(json.dumps(settings, sort_keys=True, default=str).encode())
    for key in sorted(settings):
        if key.endswith(CONFIG_PATH_SUFFIX) and isinstance(settings[key], str):
            named = resolve_config_path(config, settings[key])
            h.update(f"{key}={sha256_of(named) if os.path.isfile(named) else settings[key]}".encode())


def config_fingerprint(path: str = CONFIG, overlays: Optional[List[str]] = None) -> str:
    """SHA-256 of a config's settings and of every overlay the rows add to it (default :func:`row_overlays`),
    each with the files it names (:func:`_hash_settings`): the ``config_sha256`` of a results file. An overlay's
    name is part of what a row runs; the config's is not (the same config read from another folder)."""
    h = hashlib.sha256()
    _hash_settings(h, os.path.join(ROOT, path))
    for name in row_overlays() if overlays is None else overlays:
        h.update(f"\noverlay {name}=".encode())
        _hash_settings(h, os.path.join(ROOT, name))
    return h.hexdigest()


def _json_out(cmd: List[str], path: str) -> dict:
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(f"ablations_miniature: failed ({out.returncode}): {' '.join(cmd)}\n{out.stdout[-2000:]}"
                         f"{out.stderr[-2000:]}")
    with open(path) as f:
        return json.load(f)


def trainable_parameters(weights: str) -> int:
    """Trainable tensors' element count of a weights folder's networks, rebuilt from its options."""
    from endoufm.checkpoints import load_networks  # torch: kept out of --help

    _, nets = load_networks(weights, ("depth", "decomposition", "pose", "adjust"))
    return int(sum(p.numel() for net in nets.values() for p in net.trainable_parameters()))


def train_argv(args, extra: List[str], model: str, seed: int) -> List[str]:
    """``train.py``'s options for one run: ``CONFIG`` with the row's overlay ``extra``, ``--steps`` steps, the
    schedule's ``--lr_milestones`` (epochs of the data; none: the config's) and ``--selection_metric``, into
    ``<--out>/<model>``."""
    data = os.path.abspath(args.data)
    split = os.path.join(data, "splits")
    milestones = ["--lr_milestones", *map(str, args.lr_milestones)] if args.lr_milestones else []
    return ["--config", CONFIG, *extra, "--data_path", data, "--split", split, "--eval_split", split,
            "--log_dir", os.path.abspath(args.out), "--model_name", model, "--max_steps", str(args.steps),
            "--num_epochs", "1000", *milestones, "--selection_metric", args.selection_metric,
            "--seed", str(seed), "--num_threads", str(args.num_threads), "--overwrite"]


def run_one(args, name: str, extra: List[str], seed: int) -> dict:
    model = f"{name}_seed{seed}"
    runs = os.path.abspath(args.out)
    start = time.time()
    cmd = [sys.executable, "train.py", *train_argv(args, extra, model, seed)]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(f"ablations_miniature: training failed: {' '.join(cmd)}\n{out.stderr[-3000:]}")
    seconds = time.time() - start
    from endoufm.training.run_folder import best_weights_folder  # torch-free, but after parsing

    models = os.path.join(runs, model, "models")
    result = {"row": name, "seed": seed, "options": extra, "steps": args.steps,
              "lr_milestones": args.lr_milestones, "selection_metric": args.selection_metric,
              "train_seconds": round(seconds, 1)}
    for key, folder in (("last", os.path.join(models, "weights_last")),
                        ("selected", best_weights_folder(os.path.join(runs, model)))):
        js = os.path.join(runs, f"{model}_{key}.json")
        metrics = _json_out([sys.executable, "evaluate_depth.py", "--load_weights_folder", folder,
                             "--output_json", js, "--num_threads", str(args.num_threads)], js)
        result[f"abs_rel_{key}"] = metrics["abs_rel"]
        result[f"a1_{key}"] = metrics["a1"]
    result["selected"] = os.path.basename(best_weights_folder(os.path.join(runs, model)))
    result["trainable_parameters"] = trainable_parameters(os.path.join(models, "weights_last"))
    return result


def this_cpu() -> str:
    """The CPU and the kernels this torch picks on it (``cpu`` of a results file): the same runs on another CPU
    end a few per cent apart (docs/experiments.md, "The paper's tables in miniature")."""
    import torch

    from endoufm.devices import cpu_model

    return f"{cpu_model()}, {torch.backends.cpu.get_cpu_capability()} kernels"


def refuse_other_runs(args, held: dict, asked: dict) -> None:
    """Exit with one line if the results file ``held`` was measured on other data (``data_sha256``: the split
    folder's fingerprint, ``endoufm.datasets.splits.split_folder_fingerprint``), of another config
    (:func:`config_fingerprint`), on another CPU, at another schedule or with another thread count than the runs
    ``asked`` would append."""
    if held.get("data_sha256") != asked["data_sha256"]:
        what = ("was written before data fingerprints" if "data_sha256" not in held
                else f"holds runs on other data ({held.get('data')}: another split folder fingerprint)")
        raise SystemExit(f"ablations_miniature: {args.output_json} {what}, not --data {args.data}: "
                         "name another --output_json")
    if held.get("config_sha256") != asked["config_sha256"]:
        what = ("was written before config records" if "config_sha256" not in held
                else f"holds runs of another {CONFIG} (its settings, the rows' overlays or the files they name have changed)")
        raise SystemExit(f"ablations_miniature: {args.output_json} {what}: name another --output_json")
    if held.get("cpu") != asked["cpu"]:
        what = "was written before CPU records" if "cpu" not in held else f"was measured on {held['cpu']}"
        raise SystemExit(f"ablations_miniature: {args.output_json} {what}, not on this CPU ({asked['cpu']}): "
                         "name another --output_json (--also_json pools files in one table)")
    old, new = schedule(held), schedule(asked)
    if old != new:
        raise SystemExit(f"ablations_miniature: {args.output_json} holds runs of "
                         + " ".join(f"--{k} {v}" for k, v in zip(SCHEDULE_KEYS, old)) + ", not "
                         + " ".join(map(str, new)) + ": name another --output_json")


SCHEDULE_KEYS = ("steps", "lr_milestones", "selection_metric", "num_threads")


def schedule(results: dict) -> tuple:
    """A results file's ``SCHEDULE_KEYS``; files written before a key ran the config's milestones, the default
    selection, 2 threads."""
    return (results.get("steps"), results.get("lr_milestones") or [], results.get("selection_metric", "auto"),
            results.get("num_threads", 2))


def pooled_results(paths: List[str]) -> dict:
    """The runs of several results files as one, for the table (``--also_json``): the same data (fingerprint),
    schedule and thread count, no row and seed twice; ``sources`` names each file's CPU, seeds and zero-shot."""
    pooled: dict = {"runs": [], "sources": []}
    where: Dict[tuple, str] = {}
    first = None
    for path in paths:
        try:
            with open(path) as f:
                held = json.load(f)
        except (OSError, ValueError) as exc:
            raise SystemExit(f"ablations_miniature: results file {path}: {exc}")
        mine = (held.get("data_sha256"), held.get("config_sha256"), *schedule(held))
        first = first or (path, mine)
        if mine != first[1]:
            raise SystemExit(f"ablations_miniature: {path} holds runs of other data, config or schedule than "
                             f"{first[0]} (data_sha256, config_sha256, {', '.join(SCHEDULE_KEYS)}): {mine} against {first[1]}")
        for r in held["runs"]:
            if (r["row"], r["seed"]) in where:
                raise SystemExit(f"ablations_miniature: {r['row']} seed {r['seed']} is in both "
                                 f"{where[(r['row'], r['seed'])]} and {path}")
            where[(r["row"], r["seed"])] = path
            pooled["runs"].append(r)
        pooled["sources"].append({"file": os.path.basename(path), "cpu": held.get("cpu", "CPU not recorded"),
                                  "seeds": sorted({r["seed"] for r in held["runs"]}),
                                  "zero_shot": held.get("zero_shot", {})})
    return pooled


def main(argv=None) -> int:
    args = parse_args(argv)
    from endoufm.datasets.splits import split_folder_fingerprint  # after parsing: --help stays fast
    from scripts import demo  # the zero-shot stand-in's command

    if args.also_json and not args.table_md:
        raise SystemExit("ablations_miniature: --also_json pools results files for the table: name --table_md")
    table = rows(args.steps)
    names = [] if args.rows == ["none"] else (args.rows or list(table))
    unknown = [n for n in names if n not in table]
    if unknown:
        raise SystemExit(f"ablations_miniature: unknown row(s) {unknown}; rows: {', '.join(table)}")
    split = os.path.join(os.path.abspath(args.data), "splits")
    if not os.path.isdir(split):
        raise SystemExit(f"ablations_miniature: --data {args.data}: expected a dataset folder holding splits/")
    held = os.path.isfile(args.output_json)
    # the fingerprint reads every GT array: only for runs to append or a results file to start
    recorded = bool(names) or not held
    results = {"config": CONFIG, "data": os.path.abspath(args.data),
               "data_sha256": split_folder_fingerprint(split) if recorded else None,
               "config_sha256": config_fingerprint() if recorded else None,
               "steps": args.steps, "lr_milestones": args.lr_milestones or [],
               "selection_metric": args.selection_metric, "num_threads": args.num_threads,
               "cpu": this_cpu() if recorded else None, "runs": [], "zero_shot": {}}
    if held:
        asked = results
        with open(args.output_json) as f:
            results = json.load(f)
        if names:
            refuse_other_runs(args, results, asked)
    for alignment in ("median", "lstsq"):
        if alignment not in results["zero_shot"]:
            js = os.path.join(os.path.abspath(args.out), f"zero_shot_{alignment}.json")
            os.makedirs(os.path.dirname(js), exist_ok=True)
            results["zero_shot"][alignment] = _json_out(
                [sys.executable, "evaluate_depth.py", *demo.zero_shot_argv(
                    CONFIG, os.path.abspath(args.data), split, alignment, ["--num_threads", str(args.num_threads)],
                    js)], js)["abs_rel"]
    done = {(r["row"], r["seed"]) for r in results["runs"]}
    for name in names:
        for seed in args.seeds:
            if (name, seed) in done:
                continue
            r = run_one(args, name, table[name], seed)
            results["runs"].append(r)
            write_json(args.output_json, results, indent=2)
            print(f"{name} seed {seed}: last {r['abs_rel_last']:.4f}, selected {r['abs_rel_selected']:.4f} "
                  f"({r['selected']}), {r['trainable_parameters']} trainable, {r['train_seconds']:.0f} s", flush=True)
    write_json(args.output_json, results, indent=2)
    if args.table_md:
        write_text(args.table_md, markdown_table(pooled_results([args.output_json, *args.also_json])
                                                 if args.also_json else results))
        print(f"-> wrote {args.table_md}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
