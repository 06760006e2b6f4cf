#!/usr/bin/env python
"""Train EndoUFM: ``python train.py --config configs/endoufm_scared.yaml --data_path /data/SCARED``.

Multi-GPU: ``torchrun --nproc_per_node N train.py ...`` (DDP; --batch_size is the global batch).
"""

from endoufm.options import parse_options
from endoufm.trainer import Trainer


def main(argv=None):
    opts = parse_options(argv, description=__doc__)
    Trainer(opts).train()


if __name__ == "__main__":
    from endoufm.cli import run_cli

    run_cli(main)
