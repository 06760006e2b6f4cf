"""EndoUFM: foundation models for self-supervised monocular depth and ego-motion in endoscopy."""

__version__ = "0.1.0"
