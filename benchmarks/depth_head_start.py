#!/usr/bin/env python
"""Does the Depth Anything stand-in's head start alive? Its output at initialisation, seed by seed.

Depth Anything's relative head ends in Conv1×1(32→1) → ReLU. ``scripts/pretrain_standin.py`` builds the net with
``torch.manual_seed(seed)`` and trains it; if the last conv's pre-activation is negative on every pixel, the
ReLU outputs 0 everywhere and passes no gradient, and the build dies (docs/standin.md, "A head that starts
dead"). For each seed this prints, on held-out source-domain views rendered as the script renders them, the
share of output pixels above 0, the pre-activation's range, the last conv's bias and the mean of the features it
reads, with PyTorch's draw and with ``--depth_head_bias positive``::

    python benchmarks/depth_head_start.py --seeds 0 1 2 3 4 5 [--encoder standin] [--views 16]

Light (a second per seed on 2 CPU cores).
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Dict, List

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)


def head_start(seed: int, bias: str, images, encoder: str, size: int) -> Dict[str, float]:
    """The head's state at initialisation for ``seed`` and ``--depth_head_bias bias``."""
    import torch

    from endoufm.networks.depth_anything import preprocess_for_depth_anything
    from endoufm.training.standin import draw_depth_stand_in, final_depth_conv

    net = draw_depth_stand_in(encoder, seed, bias).eval()  # as pretrain_depth_anything draws it
    conv = final_depth_conv(net)
    seen: Dict[str, torch.Tensor] = {}
    # copies: the ReLU after the conv works in place
    hook = conv.register_forward_hook(lambda m, i, o: seen.update(features=i[0].detach().clone(),
                                                                  pre=o.detach().clone()))
    with torch.no_grad():
        out = net(preprocess_for_depth_anything(images, size))
    hook.remove()
    return {"seed": seed, "depth_head_bias": bias, "positive_share": float((out > 0).float().mean()),
            "pre_min": float(seen["pre"].min()), "pre_max": float(seen["pre"].max()),
            "bias": float(conv.bias.detach()), "feature_mean": float(seen["features"].mean())}


def main(argv=None) -> List[Dict[str, float]]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4, 5])
    p.add_argument("--encoder", default="standin", help="ViT preset (pretrain_standin.py --depth_encoder)")
    p.add_argument("--views", type=int, default=16, help="held-out views (the script's val views, seed + 1000)")
    p.add_argument("--baseline_size", type=int, default=112, help="pretrain_standin.py --baseline_size")
    p.add_argument("--num_threads", type=int, default=2)
    args = p.parse_args(argv)

    import numpy as np
    import torch

    from endoufm.datasets.source_domain import SourceDomain, render_source_views
    from endoufm.training.standin import source_images

    torch.set_num_threads(args.num_threads)
    rows = []
    print("| seed | --depth_head_bias | output > 0 | pre-activation min / max | bias | feature mean |")
    print("|---|---|---|---|---|---|")
    for seed in args.seeds:
        val = render_source_views(SourceDomain(), args.views, seed + 1000)
        images = source_images(val, np.arange(len(val)))
        for bias in ("pytorch", "positive"):
            r = head_start(seed, bias, images, args.encoder, args.baseline_size)
            rows.append(r)
            print(f"| {seed} | {bias} | {r['positive_share']:.3f} | {r['pre_min']:+.4f} / {r['pre_max']:+.4f} | "
                  f"{r['bias']:+.4f} | {r['feature_mean']:.4f} |")
    return rows


if __name__ == "__main__":
    main()
