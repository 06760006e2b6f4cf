"""The network's motion per frame, scale-free: ``|t|`` over the mean depth (``selection_criteria.py``'s
``translation_over_depth``, ``loss_diagnostics.py``'s ``pose/t_over_d``; docs/training.md, "The translation the
pose net starts with")."""

from __future__ import annotations


def translation_over_depth(T, depth) -> float:
    """``|t|`` of the pose ``T`` (``B×4×4`` tensor, target → source camera) over the mean predicted depth
    (``B×1×H×W`` tensor), averaged over the batch: the motion per frame the network explains the video with."""
    t = T[:, :3, 3].norm(dim=1)
    return float((t / depth.flatten(1).mean(1)).mean())
