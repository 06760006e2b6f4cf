#!/usr/bin/env python
"""Train EndoUFM: ``python train.py --config configs/endoufm_scared.yaml --data_path /data/SCARED``.

Multi-GPU: ``torchrun --nproc_per_node N train.py ...`` (DDP; --batch_size is the global batch).
"""

from endoufm.options import parse_options


def main(argv=None):
    opts = parse_options(argv, description=__doc__)
    from endoufm.training.trainer import Trainer  # after parsing: --help does not load torch

    Trainer(opts).train()


if __name__ == "__main__":
    from endoufm.cli import run_cli

    run_cli(main)
