#!/usr/bin/env python
"""Encoder-feature drift of depth checkpoints under interpolation resizing and centre cropping.

    python scripts/scale_robustness.py --weights runs/lora_seed314/models/weights_23 \\
        runs/endoufm_scared_seed314/models/weights_25 --labels LoRA RVLoRA \\
        --frames FRAMES_DIR --output_json drift.json --plot drift.png

For every frame and scale s, the mean-pooled tapped ViT features of the frame and of its variants
(resized to s and back; centre crop of s, enlarged) are compared by cosine distance; the JSON holds the
mean per mode and scale, and the drift relative to the distance between different frames. The logic:
``endoufm/experiments/scale_robustness.py``.
"""

import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from endoufm.experiments.cli import scale_robustness_main  # noqa: E402

if __name__ == "__main__":
    from endoufm.cli import run_cli

    run_cli(scale_robustness_main)
