"""The options an evaluation runs with: a weights folder's stored ``opts.json`` overlaid with the command line's
data options (``evaluate_depth.py`` and ``evaluate_pose.py`` alike), and where saved predictions go by default.

- the data options that, left unset on the command line, take the checkpoint's stored value, are
  ``options.EVAL_STORED_DATA_KEYS`` (their command-line default is ``None``, so that "unset" can be seen);
- ``overlay_options``: the stored options (or the defaults of every group) with those given on the command line;
- ``default_predictions_path``: the two commands' defaults differ, and that difference is the ``beside_weights``
  parameter: depth (``--save_pred_disps``) writes ``<models>/predictions/<weights name>_<file>`` beside the
  weights folder (which a later save of that folder replaces), pose (``--save_pred_poses``) writes
  ``<weights folder>/<file>`` inside it.
"""

from __future__ import annotations

import argparse
import copy
import os
from typing import Optional, Sequence

from ..options import EVAL_STORED_DATA_KEYS, options_from_dict

__all__ = ["overlay_options", "default_predictions_path"]

def overlay_options(cli: argparse.Namespace, stored: Optional[argparse.Namespace],
                    frame_ids: Sequence[int]) -> argparse.Namespace:
    """A copy of ``stored`` (a checkpoint's options; ``None``: the defaults of every group) with the data options
    given on ``cli``; a data option neither gives takes its default. The frames are ``frame_ids``, no SAM label
    maps are read (``lambda_mes`` 0) and the device is the command line's."""
    opts = copy.copy(stored if stored is not None else options_from_dict({}))
    defaults = options_from_dict({})
    for key in EVAL_STORED_DATA_KEYS:
        value = getattr(cli, key, None)
        if value is not None:
            setattr(opts, key, value)
        elif getattr(opts, key, None) is None:
            setattr(opts, key, getattr(defaults, key))
    opts.frame_ids = list(frame_ids)
    opts.lambda_mes = 0.0  # no SAM label maps are needed for evaluation
    opts.device = cli.device
    return opts


def default_predictions_path(weights_folder: str, file_name: str, beside_weights: bool) -> str:
    """Where a command saves its predictions when the option is given without a file name.

    ``beside_weights``: ``<folder of weights_folder>/predictions/<weights name>_<file_name>`` (absolute; outside
    ``weights_N/``, which a later save replaces; depth); else ``<weights_folder>/<file_name>`` (pose).
    """
    if not beside_weights:
        return os.path.join(weights_folder, file_name)
    weights = os.path.abspath(weights_folder.rstrip("/"))
    return os.path.join(os.path.dirname(weights), "predictions", f"{os.path.basename(weights)}_{file_name}")
