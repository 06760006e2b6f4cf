"""The weights folders of a run a diagnostic reads (``loss_diagnostics.py``, ``position_prior.py``)."""

from __future__ import annotations

from typing import List, Optional, Sequence, Tuple

from endoufm.training.run_folder import RunFolder, epoch_name, weights_folders


def selected_weights(run: str, epochs: Optional[Sequence[int]]) -> Tuple[str, List[str], Optional[str]]:
    """``(models dir, names, error)``: the run's weights folders (``weights_init``, ``weights_N``,
    ``weights_last``), only the ``weights_N`` of ``epochs`` when given; ``error`` is the one line to print when
    there are none (else None)."""
    models = RunFolder(run).models_dir
    names = weights_folders(models)
    if epochs:
        names = [epoch_name(e) for e in epochs if epoch_name(e) in names]
    if names:
        return models, names, None
    wanted = f" for --epochs {' '.join(map(str, epochs))}" if epochs else ""
    return models, names, (f"error: {models}: no weights folders{wanted} (expected weights_N, weights_init or "
                           "weights_last)")
