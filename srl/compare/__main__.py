"""CLI: python -m srl.compare <sweep_dir or run dirs...> [--out DIR] [--metric return|success] ..."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from srl.compare.report import compare
from srl.compare.runs import CompareError


def _bounds(text: str) -> tuple[str, tuple[float, float]]:
    try:
        task, span = text.rsplit("=", 1)
        lo, hi = (float(v) for v in span.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not TASK=LO:HI, e.g. dmc/reacher_hard=0:1000") from None
    return task, (lo, hi)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m srl.compare",
        description="Compare methods across seeds and tasks (rliable: IQM, mean, median, optimality gap, "
                    "probability of improvement, 95% stratified-bootstrap CIs). Each task is compared at the "
                    "largest eval point all of its runs reached; runs without eval rows are listed and excluded.")
    parser.add_argument("paths", nargs="+", type=Path, metavar="PATH",
                        help="sweep directories (searched recursively) or run dirs")
    parser.add_argument("--out", type=Path, metavar="DIR", help="output directory (default: <first path>/compare)")
    parser.add_argument("--metric", choices=("return", "success"),
                        help="eval column to score: episode_reward or success_rate (default: return, or success "
                             "with --normalize success)")
    parser.add_argument("--normalize", choices=("raw", "minmax", "success"), default="minmax",
                        help="raw values; minmax per task (DMC [0, episode frames] but dmc/cheetah_vel, success "
                             "[0, 1], else min/max over the task's runs); success = success rate as is (default: "
                             "minmax)")
    parser.add_argument("--bounds", type=_bounds, action="append", default=[], metavar="TASK=LO:HI",
                        help="min-max bounds for a task (with --normalize minmax), repeatable, e.g. "
                             "metaworld/door-open=0:4500")
    parser.add_argument("--reps", type=int, default=1000, metavar="N", help="bootstrap resamples (default: 1000)")
    parser.add_argument("--frame", type=int, metavar="F",
                        help="compare at the last common eval point (a multiple of eval_every_frames) at or before "
                             "this frame")
    parser.add_argument("--group-by", default="aux", metavar="GROUPS",
                        help="comma-separated config groups whose .name forms the method, e.g. agent,aux, or "
                             "dotted keys for an ablation, e.g. aux,aux.horizon (default: aux)")
    args = parser.parse_args(argv)
    args.metric = args.metric or ("success" if args.normalize == "success" else "return")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        md = compare(args.paths, args.out, args.metric, args.normalize, dict(args.bounds), args.reps, args.frame,
                     [g.strip() for g in args.group_by.split(",") if g.strip()])
    except CompareError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
