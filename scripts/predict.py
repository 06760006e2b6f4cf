"""Depth for one's own images, folders or videos from a trained checkpoint (docs/evaluation.md).

    python scripts/predict.py --load_weights_folder runs/endoufm/models/weights_29 --input frame.png
    python scripts/predict.py --load_weights_folder W --input clip.mp4 --decompose --ply --camera scared
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from endoufm.options import add_predict_options, parse_options  # noqa: E402


def main(argv=None):
    opts = parse_options(argv, groups=("general",), description=__doc__, extra=add_predict_options)
    from endoufm.inference.predict import run_predict  # after parsing: --help loads no torch

    return run_predict(opts)


if __name__ == "__main__":
    from endoufm.cli import run_cli

    run_cli(main)
