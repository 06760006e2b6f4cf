"""Evaluate depth predictions with the SCARED / Hamlyn / SERV-CT / EndoNeRF protocol (docs/evaluation.md).

    python evaluate_depth.py --load_weights_folder runs/endoufm/models/weights_29 --data_path DATA --output_json r.json
    python evaluate_depth.py --ext_disp_to_eval pred_disps.npy --gt_depths splits/endovis/gt_depths.npz
    python evaluate_depth.py --baseline depth_anything --depth_anything_ckpt depth_anything_vitb14.pth --data_path DATA
"""

from endoufm.options import EVAL_DEPTH_GROUPS, add_evaluate_depth_options, parse_options


def main(argv=None):
    opts = parse_options(argv, groups=EVAL_DEPTH_GROUPS, description=__doc__, extra=add_evaluate_depth_options)
    from endoufm.evaluation.run_depth import run_depth_evaluation  # after parsing: --help loads no torch

    return run_depth_evaluation(opts)


if __name__ == "__main__":
    from endoufm.cli import run_cli

    run_cli(main)
