#!/usr/bin/env python
"""Count the parameters of EndoUFM's networks (random weights; no checkpoint needed).

    python scripts/count_params.py --config configs/endoufm_scared.yaml [--output_json counts.json]

Any option can be overridden after the config (e.g. ``--depth_adapter lora``). Prints a table of total and
trainable parameters per network (plus the depth network's parts) and optionally writes
``{"depth": {"total": N, "trainable": N}, "decomposition": {...}, "pose": {...}, "adjust": {...}}``.
"trainable" counts the tensors with ``requires_grad`` at step 0 (for DV-LoRA: A and B, not yet u and v);
"total" counts every parameter once (shared tensors once).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Dict, List, Optional, Sequence

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from endoufm.options import TRAIN_GROUPS, parse_options  # noqa: E402

NETWORKS = ("depth", "decomposition", "pose", "adjust")


def _extra(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("count_params")
    g.add_argument("--output_json", type=str, default=None, help="write the counts to this JSON file")
    g.add_argument("--networks", type=str, nargs="+", default=list(NETWORKS), choices=list(NETWORKS),
                   help="networks to build and count")


def count(net) -> Dict[str, int]:
    """{"total": every parameter once, "trainable": those with requires_grad}."""
    params = list(net.parameters())
    return {"total": sum(p.numel() for p in params),
            "trainable": sum(p.numel() for p in params if p.requires_grad)}


def format_table(counts: Dict[str, Dict[str, int]], depth_parts: Optional[Dict[str, Dict[str, int]]] = None) -> str:
    rows: List[Sequence[str]] = [("network", "total", "trainable", "total (M)", "trainable (M)")]
    for name, c in counts.items():
        rows.append((name, f"{c['total']:,}", f"{c['trainable']:,}", f"{c['total'] / 1e6:.2f}",
                     f"{c['trainable'] / 1e6:.2f}"))
        if name == "depth" and depth_parts:
            for part, pc in depth_parts.items():
                rows.append((f"  {part}", f"{pc['total']:,}", f"{pc['trainable']:,}", "", ""))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = []
    for j, r in enumerate(rows):
        lines.append("  ".join(c.ljust(widths[0]) if i == 0 else c.rjust(widths[i]) for i, c in enumerate(r)))
        if j == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> Dict[str, Dict[str, int]]:
    opts = parse_options(argv, groups=TRAIN_GROUPS, description=__doc__, extra=_extra)
    from endoufm.networks.build import build_networks  # after parsing: --help does not load torch

    names = [n for n in NETWORKS if n in opts.networks]
    nets = build_networks(opts, names=tuple(names))
    counts = {name: count(nets[name]) for name in names}
    depth_parts = nets["depth"].parameter_breakdown() if "depth" in nets and hasattr(
        nets["depth"], "parameter_breakdown") else None
    print(format_table(counts, depth_parts))
    if opts.output_json:
        folder = os.path.dirname(os.path.abspath(opts.output_json))
        os.makedirs(folder, exist_ok=True)
        with open(opts.output_json, "w") as f:
            json.dump(counts, f, indent=2)
        print(f"wrote {opts.output_json}")
    return counts


if __name__ == "__main__":
    from endoufm.cli import run_cli

    run_cli(main)
