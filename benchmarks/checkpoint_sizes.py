"""Disk use and save time of the run's checkpoint folders at a config (docs/training.md, "Checkpoints and disk use").

    python benchmarks/checkpoint_sizes.py --config configs/endoufm_scared.yaml --out_dir /tmp/sizes \\
        --output_json checkpoint_sizes.json

Builds the config's four networks (random weights: sizes do not depend on the values), names the three
pretrained files (``--depth_anything_ckpt`` etc.; only named: a trainable-only save leaves out the tensors each
network lists in ``pretrained_tensors()``, it reads no file), takes one Adam step on zero gradients (the
moments a ``training_state.pth`` holds), then writes with ``checkpoints.save_networks`` each of: a full
``weights_N``, a trainable-only ``weights_N``, and ``weights_last`` (trainable-only and full, with the training
state), ``--repeats`` times each (``os.sync`` included), reporting bytes per file and seconds per save.
"""

from __future__ import annotations

import os
import shutil
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from endoufm.options import TRAIN_GROUPS, parse_options  # noqa: E402


def add_options(p) -> None:
    g = p.add_argument_group("checkpoint sizes")
    g.add_argument("--out_dir", type=str, required=True, help="scratch folder for the saves (emptied afterwards)")
    g.add_argument("--output_json", type=str, default=None, help="write the results here")
    g.add_argument("--repeats", type=int, default=2, help="saves of each kind (the time of each is reported)")


VARIANTS = (("weights_N_full", False, False), ("weights_N_trainable_only", True, False),
            ("weights_last_trainable_only", True, True), ("weights_last_full", False, True))


def main(argv=None) -> dict:
    opts = parse_options(argv, TRAIN_GROUPS, description=__doc__.split("\n\n")[0], extra=add_options)
    import torch  # after parsing: --help does not load torch

    from endoufm.checkpoints import NETWORK_NAMES, build_seeded, save_networks  # torch: kept out of --help
    from endoufm.io.atomic import write_json  # with the others, after parsing

    if opts.num_threads > 0:
        torch.set_num_threads(opts.num_threads)
    started = time.time()
    nets = build_seeded(opts, NETWORK_NAMES)
    built = time.time() - started
    params = [p for net in nets.values() for p in net.trainable_parameters()]
    optimizer = torch.optim.Adam(params, lr=opts.learning_rate)
    for p in params:
        p.grad = torch.zeros_like(p)
    optimizer.step()
    state = {"optimizer": optimizer.state_dict(), "epoch": 0, "step": 1, "start_batch": 1}
    for key, name in (("depth_anything_ckpt", "depth_anything_vitb14.pth"), ("medsam_ckpt", "medsam_vit_b.pth"),
                      ("pose_ckpt", "resnet18-f37072fd.pth")):
        setattr(opts, key, getattr(opts, key) or name)  # named only: nothing is read
    result = {"config": opts.config, "build_s": built, "torch_threads": torch.get_num_threads(),
              "values_trainable": sum(p.numel() for p in params),
              "values_all": sum(v.numel() for net in nets.values() for v in net.state_dict().values())}
    os.makedirs(opts.out_dir, exist_ok=True)
    for name, trainable_only, with_state in VARIANTS:
        folder = os.path.join(opts.out_dir, name)
        seconds = []
        for _ in range(opts.repeats):
            t = time.time()
            save_networks(folder, nets, opts, trainable_only=trainable_only,
                          training_state=state if with_state else None)
            os.sync()
            seconds.append(time.time() - t)
        files = {f: os.path.getsize(os.path.join(folder, f)) for f in sorted(os.listdir(folder))}
        result[name] = {"bytes": sum(files.values()), "files": files, "save_s": seconds}
        print(f"{name}: {sum(files.values()) / 2**20:.1f} MiB {files}; save {', '.join(f'{s:.2f}' for s in seconds)} s",
              flush=True)
        shutil.rmtree(folder)
    if opts.output_json:
        write_json(opts.output_json, result, indent=2)
    return result


if __name__ == "__main__":
    main()
