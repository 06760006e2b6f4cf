#!/usr/bin/env python
"""Does the tiny EndoUFM measurably learn? The README's demo, with a pass/fail verdict.

Runs ``scripts/demo.py`` (synthetic data → ``configs/tiny.yaml`` training → ``evaluate_depth.py`` on the
untrained and the trained weights → ``evaluate_pose.py``) and checks that the median-scaled AbsRel on the
synthetic test split falls well below the untrained model's:

    python benchmarks/learning_check.py [--steps 450] [--max_ratio 0.8] [--output_json FILE]

Exit status 1 when ``abs_rel_trained > max_ratio · abs_rel_untrained``. Heavy (minutes on 2 CPU cores): a
benchmark, not a unit test.
"""

from __future__ import annotations

import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "scripts"))


def main(argv=None) -> int:
    from endoufm.options import new_parser, unify_booleans

    p = new_parser(__doc__)
    p.add_argument("--steps", type=int, default=450, help="training steps")
    p.add_argument("--max_ratio", type=float, default=0.8,
                   help="pass when trained AbsRel <= max_ratio x untrained AbsRel")
    p.add_argument("--out", default="demo", help="demo folder (data and run)")
    p.add_argument("--fresh", action="store_true", help="re-render the data and retrain from scratch")
    p.add_argument("--output_json", default=None, help="write the numbers and the verdict here")
    args = unify_booleans(p).parse_args(argv)

    import demo

    demo_args = ["--steps", str(args.steps), "--out", args.out]
    if args.fresh:
        demo_args.append("--fresh")
    summary = demo.main(demo_args)
    ratio = summary["abs_rel_trained"] / summary["abs_rel_untrained"]
    summary.update(ratio=ratio, max_ratio=args.max_ratio, passed=bool(ratio <= args.max_ratio))
    print(f"learning check: AbsRel ratio trained/untrained = {ratio:.3f} "
          f"({'PASS' if summary['passed'] else 'FAIL'}, threshold {args.max_ratio})")
    if args.output_json:
        with open(args.output_json, "w") as f:
            json.dump(summary, f, indent=2)
    return 0 if summary["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
