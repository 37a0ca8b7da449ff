"""Meta-RL learning check on the pixel gridworld (CPU): does a belief beat belief=none on TEST goals, and does
imagine=ldm help on that out-of-distribution split?

    python scripts/meta_learning_check.py [--seeds 5] [--frames 12000] [--workers 2] [--out DIR] [--oracle]
                                          [overrides ...]

Runs already in --out are kept (re-running into a run directory resumes or skips it), and the comparison covers
every run there, at the largest evaluation frame all of them reached (srl.compare's rule).

Trains belief=none, belief=gru and belief=gru imagine=ldm (half of the collection meta-episodes act in imaginary
tasks, nothing relabelled) for each seed (one thread per run, `--workers` runs at a time), then scores the
last-rollout return on the test goals at the final evaluation with srl.compare (IQM and mean with
stratified-bootstrap 95% CIs, probability of improvement) and prints its Markdown table, then the same for success.
Those evaluations act with the policy mean, which on this gridworld can get stuck where the policy it was trained
from (σ 0.1 draws) does not, so last it evaluates each final checkpoint with `eval.py policy=sample`
(`--sample-repeats` seeded meta-episodes per task) and prints the same statistics of that last-rollout test return.
The setting is deliberately small (gridworld/5 at 32x32 pixels, 3 rollouts of 20 steps, small networks) so the
whole check (5 seeds) fits about 70 minutes on 2 cores; extra arguments are train.py overrides applied to every
run (e.g. belief.input=state: the belief reads the grid position, not the pixel latent; about 5 minutes per belief
run instead of 11). The reward is VariBAD's (task.reward_mode=varibad: −0.1 per step, 1 per step on the goal, no
early end), so a return counts how soon the goal is found and returned to; a memoryless agent cannot stay on a goal
it cannot see, and its best is one fixed path. `--oracle` adds belief=gru meta.oracle=true, trained on the train and
test goals: the papers' oracle reference, the ceiling of what imaginary tasks could give (in the sampled table only;
one more belief run per seed). Every measurement made with it is in docs/meta_learning_check.md.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # srl.compare, also when srl is not installed
# LDM as its paper runs it: imaginary data only from meta-episodes collected in imaginary tasks (half of them).
METHODS = {"none": ["belief=none"], "gru": ["belief=gru"],
           "gru+ldm": ["belief=gru", "imagine=ldm", "imagine.fraction=0", "imagine.collect=0.5"]}
ORACLE = {"gru+oracle": ["belief=gru", "meta.oracle=true"]}
COMMON = ["task=gridworld/5", "task.image_size=32", "task.reward_mode=varibad", "meta.rollouts=3", "aux=none",
          "agent.batch_size=64", "agent.hidden_dim=256", "agent.lr=3e-4", "agent.num_seed_frames=1000",
          "agent.num_expl_steps=500", "task.stddev_duration=6000", "meta.batch=8", "eval_every_frames=2000",
          "checkpoint_every_frames=4000", "save_video=false", "device=cpu"]


def train(run_dir: Path, overrides: list[str]) -> tuple[Path, int, float]:
    """One train.py run; (run_dir, exit status, minutes)."""
    start = time.time()
    with open(run_dir.parent / f"{run_dir.name}.log", "w") as log:
        code = subprocess.call([sys.executable, str(ROOT / "train.py"), *overrides, f"hydra.run.dir={run_dir}"],
                               cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                               env={**os.environ, "OMP_NUM_THREADS": "1"})
    return run_dir, code, (time.time() - start) / 60


def sampled_return(run_dir: Path, repeats: int) -> float:
    """Last-rollout return on the test goals of the run's final checkpoint, drawing actions at its σ."""
    subprocess.run([sys.executable, str(ROOT / "eval.py"), f"checkpoint={run_dir / 'checkpoint.pt'}", "device=cpu",
                    "policy=sample", f"meta_repeats={repeats}", f"out={run_dir / 'eval_sample.json'}"], cwd=ROOT,
                   check=True, capture_output=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    return json.loads((run_dir / "eval_sample.json").read_text())["test"]["return"][-1]


def sampled_table(scores: dict[str, list[float]], reps: int) -> str:
    """Markdown: IQM and mean (95% stratified-bootstrap CIs) per method and P(X > Y) for each pair."""
    import numpy as np

    from srl.compare.stats import aggregate, probability_of_improvement

    task = "test, last rollout, sampled"
    final = {task: {m: np.array(v) for m, v in scores.items()}}
    table, poi = aggregate(final, reps), probability_of_improvement(final, reps)
    table, poi = table[table["task"] == task], poi[poi["task"] == task]  # not the (same) across-task rows
    lines = ["| method | runs | IQM | mean |", "|---|---|---|---|"]
    for method in scores:
        rows = table[table["method"] == method].set_index("metric")
        cell = lambda k: f"{rows.loc[k, 'value']:.2f} [{rows.loc[k, 'lo']:.2f}, {rows.loc[k, 'hi']:.2f}]"  # noqa: E731
        lines.append(f"| {method} | {len(scores[method])} | {cell('iqm')} | {cell('mean')} |")
    lines += ["", "| P(X > Y) | value |", "|---|---|"]
    for _, r in poi.iterrows():
        lines.append(f"| {r['x']} > {r['y']} | {r['value']:.2f} [{r['lo']:.2f}, {r['hi']:.2f}] |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--first-seed", type=int, default=1, help="add seeds to an --out that has earlier ones")
    parser.add_argument("--frames", type=int, default=12000, help="training frames per run")
    parser.add_argument("--workers", type=int, default=2, help="runs at a time (one thread each)")
    parser.add_argument("--out", type=Path, default=None, help="default: runs/meta_check/<time>")
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap resamples")
    parser.add_argument("--sample-repeats", type=int, default=12, help="meta-episodes per task, sampled evaluation")
    parser.add_argument("--oracle", action="store_true", help="also train gru on train + test goals (a ceiling)")
    parser.add_argument("overrides", nargs="*", help="extra train.py overrides for every run")
    args = parser.parse_args()
    for key in ("seeds", "frames", "workers", "reps", "sample_repeats"):
        if getattr(args, key) < 1:
            parser.error(f"--{key.replace('_', '-')} {getattr(args, key)}: must be a positive integer")
    out = (args.out or ROOT / "runs" / "meta_check" / time.strftime("%Y.%m.%d_%H%M%S")).resolve()
    out.mkdir(parents=True, exist_ok=True)
    methods = {**METHODS, **(ORACLE if args.oracle else {})}
    jobs = [(out / f"{method}_s{seed}", [*COMMON, *extra, f"num_train_frames={args.frames}", f"seed={seed}",
                                         *args.overrides])
            for seed in range(args.first_seed, args.first_seed + args.seeds) for method, extra in methods.items()]
    print(f"{len(jobs)} runs of {args.frames} frames, {args.workers} at a time, in {out}", flush=True)
    failed = []
    with ThreadPoolExecutor(args.workers) as pool:
        for run_dir, code, minutes in pool.map(lambda job: train(*job), jobs):
            print(f"  {run_dir.name}: {'ok' if code == 0 else f'exit {code}'} in {minutes:.1f} min", flush=True)
            if code != 0:
                failed.append(run_dir.name)
    if failed:
        print(f"failed runs (see their .log beside them): {', '.join(failed)}")
        return 1
    from srl.compare import compare
    from srl.compare.runs import find_run_dirs

    # eval.csv's episode_reward/success_rate of a meta run are the last rollout on the test goals (srl/trainer.py).
    # The method label is belief+imagine, which would merge an oracle run into gru: those tables leave it out.
    real = [d for d in find_run_dirs([out]) if not d.name.startswith(tuple(ORACLE))]
    groups = ["belief", "imagine"]
    print(compare(real, out / "compare", metric="return", normalize="raw", reps=args.reps, group_by=groups))
    print(compare(real, out / "compare_success", metric="success", normalize="success", reps=args.reps,
                  group_by=groups))
    run_dirs = sorted(path.parent for path in out.glob("*_s*/checkpoint.pt"))  # every run, as compare() does
    with ThreadPoolExecutor(args.workers) as pool:
        returns = list(pool.map(lambda run_dir: sampled_return(run_dir, args.sample_repeats), run_dirs))
    scores: dict[str, list[float]] = {}
    for run_dir, value in zip(run_dirs, returns):
        scores.setdefault(run_dir.name.rsplit("_s", 1)[0], []).append(value)
    print(f"\n## Sampled evaluation (eval.py policy=sample, {args.sample_repeats} meta-episodes per task)\n")
    print(sampled_table(scores, args.reps))
    return 0


if __name__ == "__main__":
    sys.exit(main())
