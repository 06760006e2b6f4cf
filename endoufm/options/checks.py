"""Option values checked once parsed (defaults, configs and command line together): ``check_options`` raises
``OptionsError`` naming the first bad option and what it expects, before any long work starts.
"""

from __future__ import annotations

import argparse
from typing import Any, Dict, Iterable

from ..errors import EndoUFMError

__all__ = ["OptionsError", "check_options", "check_values", "check_disp_heads_init", "NUM_OUTPUT_SCALES"]


class OptionsError(EndoUFMError, ValueError):
    """A configuration file or an option value is not what EndoUFM expects."""


NUM_OUTPUT_SCALES = 4
"""The depth network predicts disparities at 4 scales (0..3; ``networks.depth_net``), every sample carries its frames
at those 4 scales (``datasets.base``), and ``--scales`` picks among them: the one place that says how many."""

# option -> (smallest allowed value, whether the bound itself is allowed); checked when the option exists
_LOWER_BOUNDS: Dict[str, Any] = {
    "batch_size": (1, True), "num_epochs": (1, True), "learning_rate": (0, False), "max_steps": (0, True),
    "log_frequency": (1, True), "save_frequency": (1, True), "save_every_steps": (0, True), "snapshot_every_steps": (0, True), "keep_last_n": (0, True),
    "scheduler_gamma": (0, False), "num_workers": (0, True), "num_threads": (0, True),
    "min_depth": (0, False), "pose_output_scale": (0, False), "adapter_rank": (1, True), "decomp_adapter_rank": (1, True),
    "decomp_adapter_blocks": (0, True), "dvlora_warmup_steps": (0, True), "mes_min_pixels": (0, True),
    "lambda_ms": (0, True), "lambda_a": (0, True), "lambda_ds": (0, True), "lambda_mes": (0, True),
    "lambda_gc": (0, True), "gc_start_epoch": (0, True),
    "visualize_every": (1, True), "min_valid_pixels": (0, True),
}


def _check_device(value: str) -> None:
    if value in ("auto", "cpu"):
        return
    if not (value == "cuda" or value.startswith("cuda:")):
        if value == "mps":
            return
        raise OptionsError(f"--device: expected 'auto', 'cpu', 'cuda' or 'cuda:N', got {value!r}")
    index = value[5:]
    if index and not index.isdigit():
        raise OptionsError(f"--device: expected 'cuda:N' with N a GPU number, got {value!r}")
    import torch  # lazy: keeps --help torch-free

    if not torch.cuda.is_available():
        raise OptionsError(f"--device {value}: no CUDA GPU is available here (torch.cuda.is_available() is "
                           "False); use --device cpu or --device auto")
    if index and int(index) >= torch.cuda.device_count():
        raise OptionsError(f"--device {value}: this machine has {torch.cuda.device_count()} CUDA GPU(s) "
                           f"(cuda:0 .. cuda:{torch.cuda.device_count() - 1})")


def check_values(opts: argparse.Namespace, names: Iterable[str]) -> None:
    """The single-option checks (lower bounds; ``height`` and ``width`` multiples of 16) of the options ``names``
    that ``opts`` has: what ``check_options`` applies to all of them at parse time, for a caller holding
    options that did not come through the parser (``networks.build`` on stored or hand-made options)."""
    values = vars(opts)
    for name in names:
        value = values.get(name)
        if name in _LOWER_BOUNDS and value is not None and not isinstance(value, bool):
            low, inclusive = _LOWER_BOUNDS[name]
            if value < low or (value == low and not inclusive):
                expect = f">= {low}" if inclusive else f"> {low}"
                raise OptionsError(f"--{name}: expected a value {expect}, got {value}")
        if name in ("height", "width") and value is not None and (value <= 0 or value % 16):
            raise OptionsError(f"--{name}: expected a positive multiple of 16 (the depth net's token grid is "
                               f"H/16 x W/16), got {value}")


def check_disp_heads_init(opts: argparse.Namespace) -> None:
    """``--disp_heads_init depth_anything`` copies ``--depth_anything_ckpt``'s relative head into the ViT depth
    net's heads: it needs that file and ``--depth_net depth_anything``. Options without it pass."""
    values = vars(opts)
    if values.get("disp_heads_init", "random") == "random":
        return
    if values.get("depth_net", "depth_anything") != "depth_anything":
        raise OptionsError(f"--disp_heads_init {values['disp_heads_init']}: starts the heads of --depth_net "
                           f"depth_anything, not of {values['depth_net']}")
    if not values.get("depth_anything_ckpt"):
        raise OptionsError(f"--disp_heads_init {values['disp_heads_init']}: copies the relative head of "
                           "--depth_anything_ckpt, and none is given")


def check_options(opts: argparse.Namespace) -> argparse.Namespace:
    """Check option values once parsed (defaults, configs and command line together); raises
    ``OptionsError`` naming the first bad option and what it expects. Only the options ``opts`` has are
    checked (each entry point holds its own groups)."""
    values = vars(opts)
    check_values(opts, list(_LOWER_BOUNDS) + ["height", "width"])
    if values.get("max_depth") is not None and values.get("min_depth") is not None \
            and values["max_depth"] <= values["min_depth"]:
        raise OptionsError(f"--max_depth: expected a value > --min_depth {values['min_depth']}, "
                           f"got {values['max_depth']}")
    frame_ids = values.get("frame_ids")
    if frame_ids is not None:
        if not frame_ids or frame_ids[0] != 0:
            raise OptionsError(f"--frame_ids: expected the target frame 0 first, got {list(frame_ids)}")
        if len(set(frame_ids)) != len(frame_ids):
            raise OptionsError(f"--frame_ids: holds duplicates: {list(frame_ids)}")
        if "learning_rate" in values and len(frame_ids) < 2:
            raise OptionsError(f"--frame_ids: training needs at least one source frame besides 0 (e.g. 0 -1 1), "
                               f"got {list(frame_ids)}")
    milestones = values.get("lr_milestones")
    if milestones and (min(milestones) < 1 or any(b <= a for a, b in zip(milestones, milestones[1:]))):
        raise OptionsError(f"--lr_milestones: expected increasing epoch numbers >= 1, got {list(milestones)}")
    scales = values.get("scales")
    if scales is not None:
        bad = [s for s in scales if not 0 <= s < NUM_OUTPUT_SCALES]
        if not scales or bad or len(set(scales)) != len(scales):
            raise OptionsError(f"--scales: expected distinct values among 0..{NUM_OUTPUT_SCALES - 1} (the depth "
                               f"net's {NUM_OUTPUT_SCALES} output scales), got {list(scales)}")
    if values.get("resume") is not None and values.get("overwrite"):
        raise OptionsError("--overwrite: cannot be combined with --resume (one deletes what the other continues)")
    check_disp_heads_init(opts)
    if values.get("device") is not None:
        _check_device(values["device"])
    return opts
