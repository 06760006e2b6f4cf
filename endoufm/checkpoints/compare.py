"""How far the authors' depth ViT and DPT are from the official Depth Anything file, per tensor group
(``scripts/convert_checkpoint.py --compare_encoder``).

The authors load the official file with ``strict=False`` into modules named ``encoder.*``, while the file's ViT
keys are ``pretrained.*``: if that is the file they used, only the DPT loaded and their ViT trained from random
weights (it is frozen in their training, so it stayed random). Their released ``depth_model.pth`` settles it: a
ViT group equal to the official tensors (relative difference 0) was loaded; one at a relative difference of
order 1 (unrelated tensors) was not. The adapters' own tensors,
Res-DSC and the four new heads have no official counterpart and are not compared; nor are the official
``output_conv1/2`` (replaced by the heads).
"""

from __future__ import annotations

import re
from collections import OrderedDict
from typing import Any, Dict, List, Mapping

import torch

__all__ = ["tensor_group", "compare_with_official", "format_comparison"]

_NEW = re.compile(r"\.(lora_[ABUV]|residual_|dual_attention_)|^depth_head\.conv_depth_")


def tensor_group(official_key: str) -> str:
    """The report group of an official key: ``vit.embeddings``, ``vit.block.N``, ``vit.norm``,
    ``dpt.projects`` / ``dpt.resize_layers`` / ``dpt.layerN_rn`` / ``dpt.refinenetN``."""
    if official_key.startswith("pretrained."):
        rest = official_key[len("pretrained."):]
        m = re.match(r"blocks\.(\d+)\.", rest)
        if m:
            return f"vit.block.{int(m.group(1)):02d}"
        return "vit.norm" if rest.startswith("norm.") else "vit.embeddings"
    rest = official_key[len("depth_head."):]
    m = re.match(r"scratch\.(layer\d_rn|refinenet\d)", rest)
    return f"dpt.{m.group(1)}" if m else f"dpt.{rest.split('.')[0]}"


def compare_with_official(authors: Mapping[str, torch.Tensor], official: Mapping[str, Any]) -> Dict[str, Any]:
    """Per group: tensors compared, max |Δ|, relative L2 difference ‖a − o‖ / ‖o‖; keys of either file without a
    counterpart in the other (the authors' ``encoder.X`` ↔ official ``pretrained.X``, ``depth_head.X`` alike)."""
    groups: "OrderedDict[str, Dict[str, float]]" = OrderedDict()
    matched, only_authors = set(), []
    for key, value in authors.items():
        if _NEW.search(key) or not torch.is_tensor(value):
            continue
        okey = "pretrained." + key[len("encoder."):] if key.startswith("encoder.") else key
        ref = official.get(okey)
        if ref is None or tuple(ref.shape) != tuple(value.shape):
            only_authors.append(key)
            continue
        matched.add(okey)
        a, o = value.double().reshape(-1), ref.double().reshape(-1)
        g = groups.setdefault(tensor_group(okey), {"tensors": 0, "diff_sq": 0.0, "ref_sq": 0.0, "max_abs": 0.0})
        g["tensors"] += 1
        g["diff_sq"] += float(((a - o) ** 2).sum())
        g["ref_sq"] += float((o ** 2).sum())
        g["max_abs"] = max(g["max_abs"], float((a - o).abs().max()) if a.numel() else 0.0)
    only_official = sorted(k for k in official if k not in matched and not k.startswith(
        ("depth_head.scratch.output_conv1.", "depth_head.scratch.output_conv2.")))
    rows = [{"group": name, "tensors": g["tensors"], "max_abs_diff": g["max_abs"],
             "rel_l2_diff": (g["diff_sq"] ** 0.5) / max(g["ref_sq"] ** 0.5, 1e-30)}
            for name, g in sorted(groups.items())]
    return {"groups": rows, "only_in_authors_file": sorted(only_authors), "only_in_official_file": only_official,
            "vit_loaded": _verdict([r for r in rows if r["group"].startswith("vit.")]),
            "dpt_loaded": _verdict([r for r in rows if r["group"].startswith("dpt.")])}


def _verdict(rows: List[Dict[str, Any]]) -> str:
    if not rows:
        return "not compared"
    if all(r["max_abs_diff"] == 0 for r in rows):
        return "yes: identical to the official file"
    if all(r["rel_l2_diff"] < 1e-3 for r in rows):
        return "yes, to float rounding"
    if all(r["rel_l2_diff"] > 0.5 for r in rows):
        return "no: unrelated to the official tensors (not loaded, or another file)"
    return "partly: some groups equal the official file, others differ (see the table)"


def format_comparison(report: Mapping[str, Any]) -> str:
    """The report as a text table plus the two verdicts."""
    lines = [f"{'group':<20} {'tensors':>7} {'max |diff|':>12} {'rel. L2 diff':>13}"]
    for r in report["groups"]:
        lines.append(f"{r['group']:<20} {r['tensors']:>7} {r['max_abs_diff']:>12.4g} {r['rel_l2_diff']:>13.4g}")
    for side in ("only_in_authors_file", "only_in_official_file"):
        keys = report[side]
        if keys:
            lines.append(f"{side.replace('_', ' ')} ({len(keys)}): {', '.join(keys[:6])}"
                         + (" ..." if len(keys) > 6 else ""))
    lines.append(f"ViT loaded from the official file: {report['vit_loaded']}")
    lines.append(f"DPT loaded from the official file: {report['dpt_loaded']}")
    return "\n".join(lines)
