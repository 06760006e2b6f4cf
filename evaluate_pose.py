"""Evaluate relative camera poses on SCARED's pose sequences (docs/evaluation.md).

    python evaluate_pose.py --load_weights_folder runs/endoufm/models/weights_29 --data_path DATA --eval_split sequence1
    python evaluate_pose.py --pred_poses_file pred_poses_sequence1.npz --eval_split sequence1 --output_json ate.json
"""

from endoufm.options import EVAL_POSE_GROUPS, add_evaluate_pose_options, parse_options


def main(argv=None):
    opts = parse_options(argv, groups=EVAL_POSE_GROUPS, description=__doc__, extra=add_evaluate_pose_options)
    from endoufm.evaluation.run_pose import run_pose_evaluation  # after parsing: --help loads no torch

    return run_pose_evaluation(opts)


if __name__ == "__main__":
    from endoufm.cli import run_cli

    run_cli(main)
