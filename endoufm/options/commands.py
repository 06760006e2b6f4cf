"""The command groups of the evaluation and prediction commands: ``evaluate_depth.py``, ``evaluate_pose.py`` and
``scripts/predict.py`` (each shows the shared groups it needs plus its own group, defined here).
"""

from __future__ import annotations

import argparse

__all__ = ["EVAL_STORED_DATA_KEYS", "CAMERA_PRESETS", "add_evaluate_depth_options",
           "add_evaluate_pose_options", "add_predict_options", "drop_option"]

EVAL_STORED_DATA_KEYS = ("data_path", "dataset", "layout", "img_ext", "height", "width", "eval_split", "num_workers",
                         "hamlyn_crop", "hamlyn_intrinsics", "endonerf_depth_scaling", "endonerf_mask_tools")
"""The data options of ``evaluate_depth.py`` and ``evaluate_pose.py`` that, left unset on the command line, take the
checkpoint's stored value (their command-line default is ``None``, so that "unset" can be seen;
``endoufm.evaluation.stored_options.overlay_options`` overlays them)."""

CAMERA_PRESETS = ("scared", "hamlyn")
"""``--camera`` names: SCARED's normalised K (all of SCARED) and the authors' fixed Hamlyn K (288×256)."""


def add_evaluate_depth_options(parser) -> None:
    """The options of ``evaluate_depth.py`` beyond the general, data, depth and eval groups."""
    parser.set_defaults(**{k: None for k in EVAL_STORED_DATA_KEYS})
    g = parser.add_argument_group("evaluate_depth")
    g.add_argument("--load_weights_folder", type=str, default=None,
                   help="weights_N folder (opts.json + depth.pth); its options rebuild the model, and the data "
                        "options not given here (--data_path, --dataset, --layout, --height, ...) default to its own")
    g.add_argument("--gt_depths", type=str, default=None,
                   help="GT depths .npz (key 'data', N×h×w, read frame by frame); default: gt_depths.npz beside "
                        "the split file if it exists, else the dataset's GT files under --data_path")
    g.add_argument("--ext_disp_to_eval", type=str, default=None,
                   help="precomputed disparities (.npy N×h×w, or .npz key 'data') in split order; no model and no "
                        "images are needed")
    g.add_argument("--save_pred_disps", type=str, nargs="?", const="", default=None, metavar="FILE",
                   help="save the evaluated disparities (N×h×w float32 .npy, the network's scaled disparities; "
                        "written to a temporary file, renamed when complete); without a value: "
                        "<folder of load_weights_folder>/predictions/<weights name>_pred_disps_<split>.npy "
                        "(outside the weights folder, which a later save replaces)")
    g.add_argument("--output_json", type=str, default=None,
                   help="write the summary JSON here and the per-image CSV beside it (<name>_per_image.csv)")
    g.add_argument("--visualize_dir", type=str, default=None,
                   help="write per image a montage (input | predicted depth | GT | Abs Rel), the single "
                        "pictures with colour bars (depth in mm, Abs Rel on 0–0.2), the raw .npy arrays, and "
                        "summary.md (metrics and the best / median / worst frames)")
    g.add_argument("--visualize_every", type=int, default=1, help="visualise every N-th image")
    g.add_argument("--baseline", type=str, default=None, choices=["depth_anything"],
                   help="zero-shot baseline: a plain Depth Anything checkpoint (--depth_anything_ckpt, "
                        "--depth_encoder, --depth_anything_version), whose output is relative inverse depth")
    g.add_argument("--baseline_alignment", type=str, default="median", choices=["median", "lstsq"],
                   help="baseline alignment: median scaling of 1/output, or least-squares scale and shift "
                        "in inverse depth")
    g.add_argument("--baseline_size", type=int, default=518,
                   help="baseline input: shorter side (multiples of 14), as Depth Anything's preprocessing")
    g.add_argument("--gt_rescale_max", type=float, default=-1.0,
                   help="rescale each GT frame to this maximum before masking (-1: the dataset default, 150 for "
                        "EndoNeRF, none otherwise; 0: never)")
    g.add_argument("--on_missing_gt", type=str, default="report", choices=["report", "error"],
                   help="a frame without valid GT in the range: list it and leave it out of the means, or stop")
    g.add_argument("--allow_aspect_change", action="store_true",
                   help="accept predictions (--ext_disp_to_eval maps, or the frames the model sees) whose aspect "
                        "ratio differs from the GT's (stretched)")
    g.add_argument("--min_valid_pixels", type=int, default=10,
                   help="a frame with fewer valid GT pixels (in the depth range) is reported and left out of the "
                        "means, like a frame without GT (--on_missing_gt); 1 = every frame with any valid pixel, "
                        "as the authors' code")
    g.add_argument("--batch_size", type=int, default=8, help="images per forward pass")
    g.add_argument("--bootstrap_samples", type=int, default=1000,
                   help="95 %% bootstrap interval of every metric over the test frames (the JSON's ci95 and the "
                        "printed table), this many resamplings drawn from --seed; 0 = none")


def drop_option(parser: argparse.ArgumentParser, flag: str) -> None:
    """Remove ``flag`` (a shared group's option this command has no use for) from ``parser`` and its help."""
    action = parser._option_string_actions.get(flag)
    if action is None:
        return
    for group in parser._action_groups:
        if action in group._group_actions:
            group._group_actions.remove(action)
    parser._actions.remove(action)
    for option in action.option_strings:
        parser._option_string_actions.pop(option, None)


def add_evaluate_pose_options(parser) -> None:
    """The options of ``evaluate_pose.py`` beyond the general and data groups (``parse_options(extra=...)``).

    Data options left unset (``--data_path``, ``--dataset``, ``--layout``, ``--img_ext``, ``--height``,
    ``--width``, ``--num_workers``) take the checkpoint's stored values.
    """
    parser.set_defaults(**{k: None for k in EVAL_STORED_DATA_KEYS})
    drop_option(parser, "--seed")  # the pose protocol draws nothing at random: an accepted --seed would do nothing
    g = parser.add_argument_group("evaluate_pose")
    g.add_argument("--load_weights_folder", type=str, default=None,
                   help="weights_N folder with opts.json and pose.pth (the model path)")
    g.add_argument("--gt_poses_file", type=str, default=None,
                   help="GT relative poses (.npz, key 'data', N×4×4); default: gt_poses_<name>.npz beside the "
                        "split file test_files_<name>.txt (the shipped splits/endovis/gt_poses_sequence{1,2}.npz)")
    g.add_argument("--pred_poses_file", type=str, default=None,
                   help="evaluate saved relative poses (.npz key 'data' or .npy, N×4×4, same convention as the "
                        "GT: camera f → camera f+1) without a model")
    g.add_argument("--save_pred_poses", type=str, nargs="?", const="", default=None, metavar="FILE",
                   help="save the predicted relative poses (.npz, key 'data'); without a value: "
                        "<load_weights_folder>/pred_poses_<split>.npz")
    g.add_argument("--output_json", type=str, default=None, help="write the summary JSON here")
    g.add_argument("--plot", type=str, default=None, metavar="FILE.png",
                   help="draw the Sim(3)-aligned predicted and GT trajectories")
    g.add_argument("--track_length", type=int, default=5, help="poses per ATE snippet (SfMLearner: 5)")
    g.add_argument("--batch_size", type=int, default=8, help="frame pairs per forward pass (model path)")


def add_predict_options(p: argparse.ArgumentParser) -> None:
    drop_option(p, "--seed")  # prediction draws nothing at random
    g = p.add_argument_group("predict")
    g.add_argument("--input", type=str, required=True, help="an image, a folder of images, or a video file")
    g.add_argument("--load_weights_folder", type=str, required=True,
                   help="weights_N folder (opts.json, depth.pth; decomposition.pth for --decompose)")
    g.add_argument("--output_dir", type=str, default=None,
                   help="where to write (default: <input without extension>_endoufm beside the input)")
    g.add_argument("--scale", type=float, default=None,
                   help="multiply depth by this factor (e.g. evaluate_depth's ratio_median → mm); "
                        "default: the network's relative units")
    g.add_argument("--output_size", type=str, default="input", choices=["input", "model"],
                   help="size of the outputs: the input image's, or the network's height×width")
    g.add_argument("--decompose", action="store_true", help="also write the reflectance / shading decomposition")
    g.add_argument("--ply", action="store_true", help="also write a coloured point cloud (.ply) per frame")
    g.add_argument("--intrinsics", type=float, nargs=4, default=None, metavar=("FX", "FY", "CX", "CY"),
                   help="pinhole intrinsics of the input images, in pixels (or fractions with "
                        "--intrinsics_normalized)")
    g.add_argument("--intrinsics_normalized", action="store_true",
                   help="--intrinsics are fractions: fx, cx of the width; fy, cy of the height")
    g.add_argument("--camera", type=str, default=None, choices=list(CAMERA_PRESETS),
                   help="intrinsics preset instead of --intrinsics: scared (0.82, 1.02, 0.5, 0.5 normalised) or "
                        "hamlyn (the authors' fixed K 1.45, 1.63, 0.55, 0.55 normalised)")
    g.add_argument("--ply_stride", type=int, default=1, help="keep every N-th pixel in x and y in the cloud")
    g.add_argument("--ply_ascii", action="store_true", help="ASCII instead of binary little-endian PLY")
    g.add_argument("--video_stride", type=int, default=1, help="process every N-th frame of a video")
    g.add_argument("--max_frames", type=int, default=0, help="stop after this many frames (0: all)")
    g.add_argument("--cmap", type=str, default="magma_r",
                   help="matplotlib colour map of the depth figure (<stem>_disp.png; magma_r: near bright)")
