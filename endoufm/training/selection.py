"""Model selection on the val split (never on test): which val entry ``--selection_metric`` names
(``selection_key``), whether an epoch's val result becomes the best record (``select``), the median-scaled depth
metrics of a val batch where the split has depth GT (``val_depth_protocol``, ``val_depth_metrics``), the
finiteness of a val batch (``outputs_finite``) and the printed validation line (``format_val_line``).

The best record ``{"epoch", "weights", "criterion", "value"}`` is written to ``models/best.json`` by
``run_folder.RunFolder.write_best`` alone, after the checkpoint it names. The val criteria computed from a
step's outputs are in ``training.step``; docs/training.md compares them.
"""

from __future__ import annotations

import math
from typing import Any, Dict, Optional

import torch
from torch.utils.data import Dataset

from .. import geometry
from ..evaluation.depth import EvalProtocol, eval_protocol, evaluate_frame
from .run_folder import epoch_name

__all__ = ["selection_key", "select", "val_depth_protocol", "val_depth_metrics", "outputs_finite",
           "format_val_line"]


def selection_key(val: Dict[str, float], metric: str) -> str:
    """The val entry ``--selection_metric`` names: ``depth/abs_rel``, ``photometric``, ``depth_consistency``,
    ``photometric_consistency`` (their sum) or ``total``; ``auto`` = ``depth/abs_rel`` when the val split has
    depth GT, else ``photometric_consistency`` (docs/training.md: the criteria measured on a lit scene)."""
    if metric == "auto":
        return "depth/abs_rel" if "depth/abs_rel" in val else "photometric_consistency"
    key = {"abs_rel": "depth/abs_rel", "val_loss": "total"}.get(metric, metric)
    if key not in val:
        raise ValueError(f"--selection_metric {metric}: the val split has no depth GT to compute "
                         "depth/abs_rel (use auto, photometric_consistency, photometric, depth_consistency or "
                         "val_loss)")
    return key


def select(best: Optional[Dict[str, Any]], epoch: int, val: Optional[Dict[str, float]], metric: str
           ) -> Optional[Dict[str, Any]]:
    """The new best record if epoch ``epoch``'s val result ``val`` has the lowest value so far of the
    ``--selection_metric`` (:func:`selection_key`), else ``None`` (``best`` stays). A value from non-finite
    outputs (``nonfinite_batches``) is never selected."""
    if val is None:
        return None
    key = selection_key(val, metric)
    if key not in val or not math.isfinite(val[key]) or val.get("nonfinite_batches", 0):
        return None
    if best is None or val[key] < best["value"]:
        return {"epoch": epoch, "weights": epoch_name(epoch), "criterion": f"val {key}", "value": val[key]}
    return None


def val_depth_protocol(dataset: Dataset, dataset_name: str) -> Optional[EvalProtocol]:
    """The depth-evaluation protocol when the val split has depth GT (else None: losses only)."""
    get_depth = getattr(dataset, "get_depth", None)
    if get_depth is None:
        return None
    try:
        get_depth(0)
    except Exception:  # noqa: BLE001 - no GT for this split: validate on the losses alone
        return None
    return eval_protocol(dataset_name)


def val_depth_metrics(dataset: Dataset, inputs: Dict, outputs: Dict, protocol: EvalProtocol, min_depth: float,
                      max_depth: float) -> Dict[str, float]:
    """Median-scaled depth metrics (``endoufm.evaluation.depth``) of the batch's frames, ``depth/<name>``."""
    scaled, _ = geometry.disp_to_depth(outputs[("disp", 0)], min_depth, max_depth)
    result: Dict[str, float] = {}
    for j, index in enumerate(inputs["index"].tolist()):
        frame = evaluate_frame(scaled[j, 0].float().cpu().numpy(), dataset.get_depth(index), protocol)
        if frame.metrics is not None:
            for k, v in frame.metrics.__dict__.items():
                result[f"depth/{k}"] = result.get(f"depth/{k}", 0.0) + v / len(inputs["index"])
    return result


def outputs_finite(outputs: Dict[Any, Any], terms: Dict[str, float]) -> bool:
    """Losses, disparities and poses of a val batch all finite."""
    if not all(math.isfinite(v) for v in terms.values()):
        return False
    tensors = [v for k, v in outputs.items() if isinstance(k, tuple) and k[0] == "disp"]
    tensors += list(outputs.get("poses", {}).values())
    return all(bool(torch.isfinite(t).all()) for t in tensors)


def format_val_line(epoch: int, result: Dict[str, float]) -> str:
    """The printed validation line: the loss totals and the depth metrics once each (per-scale loss terms
    ``L_x/scaleK`` go to TensorBoard only); depth errors in the GT's units (mm)."""
    names = sorted((k for k in result if "/scale" not in k and not k.startswith("depth/")),
                   key=lambda k: (k != "total", k))
    losses_part = ", ".join(f"{k} {result[k]:.4f}" for k in names)
    depth = [(k.split("/", 1)[1], v) for k, v in result.items() if k.startswith("depth/")]
    units = {"sq_rel": " mm", "rmse": " mm", "abs_diff": " mm"}
    depth_part = ", ".join(f"{k} {v:.4f}{units.get(k, '')}" for k, v in depth)
    return f"epoch {epoch} val: {losses_part}" + (f" | depth (median-scaled): {depth_part}" if depth_part else "")
