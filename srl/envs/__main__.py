"""`python -m srl.envs list [suite]`: print every valid task name."""
from __future__ import annotations

import argparse

from srl.envs.registry import SUITES, meta_task_names, task_names


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m srl.envs", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    listing = sub.add_parser("list", help="print the valid task names")
    listing.add_argument("suite", nargs="?", choices=list(SUITES))
    args = parser.parse_args()
    if args.command == "list":
        print("\n".join(task_names(args.suite, meta=True)))
        # One pattern for ML1's 50 families, listed one by one above.
        families = dict.fromkeys("metaworld/ml1-<task>" if name.startswith("metaworld/ml1-") else name
                                 for name in meta_task_names(args.suite))
        families = [*families, *(["gridworld/<N>"] if args.suite in (None, "gridworld") else [])]
        if families:
            print(f"# meta-RL task families (meta.rollouts=N; README, Meta-RL): {', '.join(families)}")
        if args.suite in (None, "gym"):
            print("# gym/<id> also accepts any other registered Gymnasium id with a Box action space")


if __name__ == "__main__":
    main()
