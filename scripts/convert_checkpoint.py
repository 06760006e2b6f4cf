#!/usr/bin/env python
"""Convert a released checkpoint folder into a project weights folder (docs/evaluation.md, "Released checkpoints").

    python scripts/convert_checkpoint.py --from endoufm_authors --input authors_weights/ --out converted/endoufm
    python scripts/convert_checkpoint.py --from monodepth2 --input af_sfmlearner/weights_19 --out converted/af
    python scripts/convert_checkpoint.py --from endoufm_authors --input authors_weights/ \\
        --compare_encoder depth_anything_vitb14.pth [--compare_json cmp.json]

``endoufm_authors``: ``depth_model.pth`` (required) and any of ``decompose_encoder.pth`` + ``decompose_decoder.pth``,
``adjust_net.pth``, ``pose_encoder.pth`` + ``pose.pth``. ``monodepth2`` (AF-SfMLearner, IID-SfMLearner,
monodepth2): ``encoder.pth`` + ``depth.pth`` (``--depth_net resnet18``), optionally ``pose_encoder.pth`` +
``pose.pth``. The output loads in evaluate_depth.py, scripts/predict.py, evaluate_pose.py (with pose files) and
train.py --load_weights_folder; its conversion.json says what it holds and can be used for. Loading is strict:
a key that maps nowhere, or a tensor of the network left unfilled, is one error naming them.
``--compare_encoder`` reports per tensor group how far the authors' ViT and DPT are from the official Depth
Anything file (with or without ``--out``).
"""

from __future__ import annotations

import os
import sys
from typing import Any, Dict, Optional, Sequence

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from endoufm.options import OptionsError, new_parser, unify_booleans  # noqa: E402


def build_parser():
    """The command's options (also what the experiments' prepare lines are checked against)."""
    p = new_parser(__doc__)
    p.add_argument("--from", dest="source", required=True, choices=["endoufm_authors", "monodepth2"],
                   help="layout of the input folder")
    p.add_argument("--input", required=True, help="folder holding the released .pth files")
    p.add_argument("--out", default=None, help="project weights folder to write (replaced atomically)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out folder")
    p.add_argument("--height", type=int, default=None,
                   help="input height stored in the folder's options (default: 256; monodepth2: encoder.pth's)")
    p.add_argument("--width", type=int, default=None,
                   help="input width stored in the folder's options (default: 320; monodepth2: encoder.pth's)")
    p.add_argument("--vector_adapter", default="rvlora", choices=["rvlora", "dvlora"],
                   help="endoufm_authors: name of the adapter whose keys carry lora_U/lora_V (RVLoRA and the "
                        "authors' DV-LoRA have one layout and one forward; dvlora is stored with "
                        "--dvlora_train_vectors false, as their trainer ran it)")
    p.add_argument("--input_norm", default=None, choices=["none", "monodepth2"],
                   help="input normalisation of the ResNet encoders (default: monodepth2 for --from monodepth2, "
                        "as monodepth2's ResnetEncoder; none for the authors' pose net, IID-SfMLearner's)")
    p.add_argument("--pose_output_scale", type=float, default=0.001,
                   help="the pose decoder's output factor the files were trained with: 0.001 (IID-/AF-SfMLearner, "
                        "the authors) or 0.01 (monodepth2's own pose files)")
    p.add_argument("--compare_encoder", default=None,
                   help="official Depth Anything .pth: report how far the authors' ViT / DPT are from it")
    p.add_argument("--compare_json", default=None, help="write the --compare_encoder report to this JSON file")
    p.add_argument("--num_threads", type=int, default=0, help="torch CPU threads (0 = torch's default)")
    p.add_argument("--debug", action="store_true", help="show the traceback of an error")
    return unify_booleans(p)


def main(argv: Optional[Sequence[str]] = None) -> Dict[str, Any]:
    args = build_parser().parse_args(argv)
    if args.out is None and args.compare_encoder is None:
        raise OptionsError("--out: required unless --compare_encoder is given (nothing to do)")
    if args.compare_encoder and args.source != "endoufm_authors":
        raise OptionsError("--compare_encoder: compares the authors' depth_model.pth; use --from endoufm_authors")
    if args.out and os.path.abspath(args.out) == os.path.abspath(args.input):
        raise OptionsError("--out: must not be the --input folder (the conversion replaces --out)")
    if args.out and os.path.exists(args.out) and not args.overwrite:
        raise OptionsError(f"--out {args.out} exists; pass --overwrite to replace it")
    import torch  # after parsing: --help does not load torch

    from endoufm.checkpoints.compare import compare_with_official, format_comparison
    from endoufm.checkpoints.convert import convert_folder, read_state
    from endoufm.io.atomic import write_json
    from endoufm.networks.pretrained.common import load_checkpoint_file

    if args.num_threads > 0:
        torch.set_num_threads(args.num_threads)
    result: Dict[str, Any] = {}
    if args.compare_encoder:
        authors = read_state(os.path.join(args.input, "depth_model.pth"))
        report = compare_with_official(authors, load_checkpoint_file(args.compare_encoder))
        print(format_comparison(report))
        if args.compare_json:
            write_json(args.compare_json, report, indent=2)
        result["comparison"] = report
    if args.out:
        record = convert_folder(args.source, args.input, args.out, args.height, args.width,
                                args.vector_adapter, args.input_norm, args.pose_output_scale)
        print(f"wrote {args.out}: {', '.join(record['networks'])} ({record['from']}, {record['height']}x"
              f"{record['width']})")
        for line in record["usable_for"]:
            print(f"  usable for: {line}")
        for line in record["not_usable_for"] + record["notes"]:
            print(f"  note: {line}")
        result["conversion"] = record
    return result


if __name__ == "__main__":
    from endoufm.cli import run_cli

    run_cli(main)
