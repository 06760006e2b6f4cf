"""The run a diagnostic reads (``loss_diagnostics.py``, ``position_prior.py``): its options, its weights folders,
the dataset and split folder it is evaluated on."""

from __future__ import annotations

import argparse
import os
from typing import List, Optional, Sequence, Tuple

from endoufm.training.run_folder import RunFolder, epoch_name, step_folders, weights_folders


def add_run_arguments(p: argparse.ArgumentParser, data_help: str, splits_help: str) -> None:
    """``--run``, ``--data``, ``--splits``, ``--epochs``, ``--snapshots``: what :func:`selected_weights` and
    :func:`data_and_splits` read."""
    p.add_argument("--run", required=True, help="run folder (holds models/weights_N)")
    p.add_argument("--data", required=True, help=data_help)
    p.add_argument("--splits", default=None, help=splits_help)
    p.add_argument("--epochs", type=int, nargs="*", default=None, help="epochs to analyse (default: all)")
    p.add_argument("--snapshots", action="store_true",
                   help="analyse the run's models/step_S folders (train.py --snapshot_every_steps; step_0 is the "
                        "initialisation) instead of its epochs")


def data_and_splits(args: argparse.Namespace) -> Tuple[str, str]:
    """Absolute ``(--data, --splits)``; ``--splits`` defaults to ``DATA/splits``."""
    data = os.path.abspath(args.data)
    return data, os.path.abspath(args.splits or os.path.join(data, "splits"))


def selected_weights(run: str, epochs: Optional[Sequence[int]], snapshots: bool = False
                     ) -> Tuple[str, List[str], Optional[str]]:
    """``(models dir, names, error)``: the run's weights folders (``weights_init``, ``weights_N``,
    ``weights_last``), only the ``weights_N`` of ``epochs`` when given, or with ``snapshots`` its ``step_S``
    folders in step order; ``error`` is the one line to print when there are none (else None)."""
    models = RunFolder(run).models_dir
    if snapshots:
        if epochs:
            return models, [], "error: give --epochs or --snapshots, not both"
        names = step_folders(models)
        return models, names, None if names else (
            f"error: {models}: no step_S folders (train the run with --snapshot_every_steps N)")
    names = weights_folders(models)
    if epochs:
        names = [epoch_name(e) for e in epochs if epoch_name(e) in names]
    if names:
        return models, names, None
    wanted = f" for --epochs {' '.join(map(str, epochs))}" if epochs else ""
    return models, names, (f"error: {models}: no weights folders{wanted} (expected weights_N, weights_init or "
                           "weights_last)")
