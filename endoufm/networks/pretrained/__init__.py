"""Official pretrained checkpoints mapped onto EndoUFM's modules, strictly (no silent strict=False)."""

from .common import CheckpointKeyError, load_checkpoint_file, load_strict

__all__ = ["CheckpointKeyError", "load_checkpoint_file", "load_strict"]
