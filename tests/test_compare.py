"""srl.compare on synthetic run directories whose scores are known."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from srl.compare import (CompareError, aggregate, compare, eval_grid, final_scores, load_runs, score_curves,
                         seed_report, task_bounds)

ROOT = Path(__file__).resolve().parents[1]
REPS = 200


def write_run(root: Path, task: str, method: str, seed: int, rewards, frames=None, planned: int | None = None,
              success=None, eval_every: int = 10_000, csv: bool = True, extra: str = "", name: str | None = None,
              episode_frames: int | None = None) -> Path:
    """A run directory as the trainer writes it: config.yaml and eval.csv (one row per evaluation)."""
    frames = list(frames if frames is not None else range(0, eval_every * len(rewards), eval_every))
    run = root / (name or f"{task.replace('/', '-')}_{method}_s{seed}")
    run.mkdir(parents=True)
    planned = planned if planned is not None else frames[-1] if frames else eval_every
    length = f"  episode_frames: {episode_frames}\n" if episode_frames is not None else ""
    (run / "config.yaml").write_text(
        f"seed: {seed}\nnum_train_frames: null\neval_every_frames: {eval_every}\n"
        f"task:\n  name: {task}\n  num_train_frames: {planned}\n{length}"
        f"agent:\n  name: drqv2\naux:\n  name: {method}\n{extra}")
    if csv:
        header = "frame,step,episode,episode_reward,episode_length,fps,total_time"
        header += ",success_rate" if success else ""
        lines = [header] + [f"{f},{f // 2},{i},{r},500,100.0,{i}" + (f",{success[i]}" if success else "")
                            for i, (f, r) in enumerate(zip(frames, rewards))]
        (run / "eval.csv").write_text("\n".join(lines) + "\n")
    return run


def scores_of(paths, metric="return", normalize="minmax", bounds=None, frame=None):
    runs = load_runs(paths)
    grids = eval_grid(runs, frame)
    curves = score_curves(runs, grids, metric, task_bounds(runs, metric, normalize, bounds))
    return runs, grids, final_scores(curves)


def cell(table: pd.DataFrame, task: str, method: str, metric: str) -> pd.Series:
    return table[(table.task == task) & (table.method == method) & (table.metric == metric)].iloc[0]


def test_mean_and_iqm_at_comparison_frame(tmp_path):
    finals = {"dmc/reacher_hard": [0, 10, 20, 30, 40, 50, 60, 1000], "dmc/walker_run": [5, 15, 25, 35, 45, 55, 65, 75]}
    for task, values in finals.items():
        for seed, v in enumerate(values):
            write_run(tmp_path, task, "srl", seed, [999, 500, v])  # earlier evals must not count
    _, grids, final = scores_of([tmp_path])
    assert all(g[-1] == 20_000 for g in grids.values())
    table = aggregate(final, reps=REPS)

    reacher = np.array(finals["dmc/reacher_hard"]) / 1000
    assert cell(table, "dmc/reacher_hard", "srl", "mean").value == pytest.approx(reacher.mean())
    # IQM of 8 runs: drop the 2 lowest and 2 highest, average the middle 4.
    assert cell(table, "dmc/reacher_hard", "srl", "iqm").value == pytest.approx((20 + 30 + 40 + 50) / 4 / 1000)
    assert cell(table, "dmc/reacher_hard", "srl", "median").value == pytest.approx(0.035)
    assert cell(table, "dmc/reacher_hard", "srl", "optimality_gap").value == pytest.approx(1 - reacher.mean())

    pooled = sorted(v / 1000 for values in finals.values() for v in values)
    assert cell(table, "all", "srl", "iqm").value == pytest.approx(np.mean(pooled[4:12]))  # middle 8 of 16
    task_means = [np.mean(v) / 1000 for v in finals.values()]
    assert cell(table, "all", "srl", "mean").value == pytest.approx(np.mean(task_means))
    assert cell(table, "all", "srl", "median").value == pytest.approx(np.median(task_means))
    assert cell(table, "all", "srl", "n_runs").value == 16


def test_cis_contain_point_and_shrink_with_more_seeds(tmp_path):
    values = [310, 420, 500, 580, 690]
    for seed, v in enumerate(values):
        write_run(tmp_path, "dmc/cheetah_run", "few", seed, [0, v])
    for seed, v in enumerate(values * 8):  # the same spread of scores, 8 times the seeds
        write_run(tmp_path, "dmc/cheetah_run", "many", seed, [0, v])
    _, _, final = scores_of([tmp_path])
    table = aggregate(final, reps=REPS)
    stats = table[table.metric != "n_runs"]
    assert ((stats.lo <= stats.value + 1e-12) & (stats.value <= stats.hi + 1e-12)).all()
    for metric in ("mean", "iqm"):
        few, many = (cell(table, "all", m, metric) for m in ("few", "many"))
        assert many.hi - many.lo < few.hi - few.lo


def test_incomplete_run_sets_comparison_frame_and_crashed_run_is_excluded(tmp_path):
    task = "dmc/walker_walk"
    for seed in range(3):
        write_run(tmp_path, task, "srl", seed, [0, 100, 200, 300, 400 + seed], planned=40_000)
        write_run(tmp_path, task, "none", seed, [0, 50, 100, 150, 200], planned=40_000)
    short = write_run(tmp_path, task, "srl", 3, [0, 100, 250], planned=40_000)  # stopped at frame 20k
    header_only = write_run(tmp_path, task, "none", 3, [], frames=[], planned=40_000)
    no_csv = write_run(tmp_path, task, "none", 4, [], frames=[], planned=40_000, csv=False)
    unevaluated = write_run(tmp_path, task, "none", 5, [], frames=[], planned=40_000, csv=False,
                            extra="num_eval_episodes: 0\n")
    (tmp_path / "srl_s0_extra" / ".hydra").mkdir(parents=True)
    (tmp_path / "srl_s0_extra" / ".hydra" / "config.yaml").write_text("seed: 0\n")  # Hydra's copy: not a run

    runs, grids, final = scores_of([tmp_path])
    status = {r.path: r.status for r in runs}
    assert len(runs) == 10
    assert status[short] == "incomplete" and status[header_only] == status[no_csv] == "crashed"
    assert status[unevaluated] == "not evaluated"
    assert list(status.values()).count("complete") == 6
    assert grids[task][-1] == 20_000
    np.testing.assert_allclose(sorted(final[task]["srl"]), [0.2, 0.2, 0.2, 0.25])
    assert len(final[task]["none"]) == 3

    md = compare([tmp_path], tmp_path / "out", reps=REPS)
    runs_table = md.split("## Runs")[1].split("## Comparison frame")[0]
    for path in (header_only, no_csv):
        row = next(line for line in runs_table.splitlines() if line.startswith(f"| {path.name} |"))
        assert "crashed" in row and "excluded" in row
    assert f"| {short.name} | srl | {task} | 3 | 20000 | 40000 | incomplete |" in runs_table
    assert f"| {task} | 20000 |" in md


def test_eval_frames_snap_to_the_eval_grid(tmp_path):
    # Evaluations land at the first episode end past each multiple of eval_every_frames.
    write_run(tmp_path, "metaworld/door-open", "a", 0, [0, 1, 2], frames=[0, 10_500, 20_250])
    write_run(tmp_path, "metaworld/door-open", "b", 0, [0, 1, 3], frames=[0, 10_000, 20_000])
    _, grids, final = scores_of([tmp_path], normalize="raw")
    assert list(grids["metaworld/door-open"]) == [0, 10_000, 20_000]
    assert final["metaworld/door-open"]["a"][0] == 2


def test_missing_seeds_are_flagged(tmp_path):
    for task in ("dmc/reacher_hard", "dmc/walker_run"):
        for seed in (1, 2, 3):
            write_run(tmp_path, task, "srl", seed, [0, 100 * seed])
            if not (task == "dmc/walker_run" and seed == 3):
                write_run(tmp_path, task, "dbc", seed, [0, 90 * seed])
    runs, _, final = scores_of([tmp_path])
    report = seed_report(runs)
    assert report["dmc/walker_run"]["dbc"] == ([1, 2], [3], [])
    assert report["dmc/reacher_hard"]["dbc"] == ([1, 2, 3], [], [])

    table = aggregate(final, reps=REPS)  # tasks with different seed counts still aggregate
    assert cell(table, "all", "dbc", "n_runs").value == 5
    assert cell(table, "all", "dbc", "mean").value == pytest.approx(np.mean([0.18, 0.135]))
    md = compare([tmp_path], tmp_path / "out", reps=REPS)
    assert "| dmc/walker_run | dbc | 2 | 1, 2 | **missing seeds [3]** |" in md


def test_runs_of_one_method_with_different_settings_or_no_common_trained_frame_are_flagged(tmp_path):
    write_run(tmp_path, "dmc/reacher_hard", "srl", 1, [0, 100])
    write_run(tmp_path, "dmc/reacher_hard", "srl", 2, [0, 120], extra="precision: bf16\nsave_video: false\n")
    write_run(tmp_path, "dmc/reacher_hard", "dbc", 1, [0, 90])
    write_run(tmp_path, "dmc/reacher_hard", "dbc", 2, [0, 80],  # bookkeeping only (EGL and OSMesa: the same pixels)
              extra="save_video: false\nrender:\n  backend: osmesa\n")
    md = compare([tmp_path], tmp_path / "out", reps=REPS)
    assert "| dmc/reacher_hard | srl | 2 | 1, 2 | **settings differ: precision (bf16 | fp32)** |" in md
    assert "| dmc/reacher_hard | dbc | 2 | 1, 2 |  |" in md
    other = tmp_path / "grid"
    write_run(other, "dmc/walker_run", "srl", 1, [0, 50, 90], eval_every=4000)
    write_run(other, "dmc/walker_run", "srl", 2, [0, 70], eval_every=10_000)
    assert "0 **(before any training" in compare([other], other / "out", reps=REPS)


def test_minmax_and_success_normalisation(tmp_path):
    task = "metaworld/door-open"
    for seed in range(3):
        write_run(tmp_path, task, "srl", seed, [100, 300 + 100 * seed], success=[0.0, 0.5 + 0.25 * seed])
        write_run(tmp_path, task, "none", seed, [200, 250], success=[0.0, 0.1])

    # Not DMC: bounds are the min and max over every eval of the task's runs (here 100 and 500).
    _, _, final = scores_of([tmp_path])
    np.testing.assert_allclose(final[task]["srl"], [0.5, 0.75, 1.0])
    np.testing.assert_allclose(final[task]["none"], [0.375] * 3)
    _, _, final = scores_of([tmp_path], bounds={task: (0.0, 1000.0)})
    np.testing.assert_allclose(final[task]["srl"], [0.3, 0.4, 0.5])
    _, _, final = scores_of([tmp_path], metric="success", normalize="success")
    np.testing.assert_allclose(final[task]["srl"], [0.5, 0.75, 1.0])

    dmc = tmp_path / "dmc"
    write_run(dmc, "dmc/cheetah_run", "srl", 0, [0, 640])
    _, _, final = scores_of([dmc])
    np.testing.assert_allclose(final["dmc/cheetah_run"]["srl"], [0.64])  # DMC returns / 1000
    with pytest.raises(CompareError, match="success_rate"):
        scores_of([dmc], metric="success", normalize="success")


def test_dmc_bounds_follow_the_episode_length(tmp_path):
    write_run(tmp_path, "dmc/cheetah_run", "srl", 0, [0, 500], episode_frames=500)  # the best return of 500 frames
    _, _, final = scores_of([tmp_path])
    np.testing.assert_allclose(final["dmc/cheetah_run"]["srl"], [1.0])
    write_run(tmp_path, "dmc/cheetah_run", "srl", 1, [0, 500], episode_frames=1000)
    with pytest.raises(CompareError, match=r"episode_frames are \[500, 1000\]"):
        scores_of([tmp_path])


def test_a_sparse_gridworld_is_scored_on_its_own_0_to_1_return_and_varibad_mode_by_min_max(tmp_path):
    for mode, root in (("sparse", tmp_path / "sparse"), ("varibad", tmp_path / "varibad")):
        for method, final_return in (("none", 0.5), ("srl", 0.0)):
            for seed in (1, 2):
                config = write_run(root, "gridworld/5", method, seed, [0.0, final_return]) / "config.yaml"
                config.write_text(config.read_text().replace("  name: gridworld/5\n",
                                                             f"  name: gridworld/5\n  reward_mode: {mode}\n"))
    _, _, sparse = scores_of([tmp_path / "sparse"])
    np.testing.assert_allclose(sparse["gridworld/5"]["none"], [0.5, 0.5])  # half the goal's return, not its best
    _, _, varibad = scores_of([tmp_path / "varibad"])  # −0.1 per step off the goal, 1 on it: no fixed range
    np.testing.assert_allclose(varibad["gridworld/5"]["none"], [1.0, 1.0])


def test_cheetah_vel_pays_its_own_reward_so_its_bounds_are_the_runs_min_and_max(tmp_path):
    # −|v − v*| per step is at most 0: dm_control's [0, episode frames] would make every score negative.
    for seed, final_return in enumerate((-600, -400, -200)):
        write_run(tmp_path, "dmc/cheetah_vel", "gru", seed, [-1000, final_return], extra="meta:\n  rollouts: 2\n")
    _, _, final = scores_of([tmp_path])
    np.testing.assert_allclose(final["dmc/cheetah_vel@meta"]["gru"], [0.5, 0.75, 1.0])  # bounds [-1000, -200]


def test_a_row_cut_mid_write_is_not_an_evaluation(tmp_path):
    run = write_run(tmp_path, "dmc/walker_walk", "srl", 0, [0, 100, 200], planned=20_000)
    eval_csv = run / "eval.csv"
    eval_csv.write_text(eval_csv.read_text()[:-1] + "\n20000,10000,2,45")  # 456.5, cut after two digits
    (runs,), grids, final = scores_of([run])
    assert runs.status == "complete" and grids["dmc/walker_walk"][-1] == 20_000
    np.testing.assert_allclose(final["dmc/walker_walk"]["srl"], [0.2])  # the 20k row written whole, not 0.045


def test_a_value_that_is_not_a_number_is_named_with_its_line(tmp_path):
    run = write_run(tmp_path, "dmc/walker_walk", "srl", 0, [0, "abc", 200])
    with pytest.raises(CompareError, match=r"eval.csv line 3: its episode_reward 'abc' is not a number"):
        scores_of([run])


def test_the_report_goes_to_a_directory_and_a_run_without_config_is_named(tmp_path, capsys):
    write_run(tmp_path / "runs", "dmc/walker_walk", "srl", 0, [0, 100])
    (config := next((tmp_path / "runs").iterdir()) / "config.yaml").rename(config.with_suffix(".bak"))
    write_run(tmp_path / "runs", "dmc/walker_walk", "srl", 1, [0, 200])
    compare([tmp_path / "runs"], tmp_path / "out", reps=REPS)
    assert f"{config.parent} holds eval.csv but no config.yaml" in capsys.readouterr().err
    (tmp_path / "a_file").write_text("")
    with pytest.raises(CompareError, match="--out .*a_file is a file: name a directory for the report"):
        compare([tmp_path / "runs"], tmp_path / "a_file", reps=REPS)


def test_a_duplicate_seed_counts_once(tmp_path):
    task = "dmc/walker_run"
    write_run(tmp_path, task, "srl", 1, [0, 100, 200], name="a")
    again = write_run(tmp_path, task, "srl", 1, [0, 900], name="b")  # the same seed, a shorter run
    write_run(tmp_path, task, "srl", 2, [0, 100, 300])
    runs, grids, final = scores_of([tmp_path])
    assert {r.path.name: r.status for r in runs}["b"] == "duplicate" and grids[task][-1] == 20_000
    np.testing.assert_allclose(sorted(final[task]["srl"]), [0.2, 0.3])
    md = compare([tmp_path], tmp_path / "out", reps=REPS)
    assert f"| {again.name} | srl | {task} | 1 | 10000 | 10000 | duplicate | **excluded**: seed 1 again (kept: a; " \
        f"it differs in task.num_train_frames) |" in md
    assert "**duplicate seeds [1]**" in md


def test_pairs_average_over_the_tasks_they_share_and_the_report_says_what_all_leaves_out(tmp_path):
    for seed in range(3):
        write_run(tmp_path, "dmc/cheetah_run", "a", seed, [0, 900])
        write_run(tmp_path, "dmc/cheetah_run", "b", seed, [0, 100])
        write_run(tmp_path, "dmc/walker_run", "a", seed, [0, 100 + seed])
        write_run(tmp_path, "dmc/walker_run", "b", seed, [0, 101 + seed])
        write_run(tmp_path, "dmc/walker_run", "c", seed, [0, 500], extra="eval_policy: sample\n")
        write_run(tmp_path, "dmc/walker_run", "d", seed, [0, 400])
    _, _, final = scores_of([tmp_path])
    poi = stats_poi(final)
    # cheetah: a always wins (1); walker: of the 9 pairs a wins 1 (102 > 101) and ties 2, so 2/9. c's single task
    # must not shrink a vs b's average to walker alone.
    assert poi.query("task == 'all' and x == 'a' and y == 'b'").value.item() == pytest.approx((1 + 2 / 9) / 2)
    md = compare([tmp_path], tmp_path / "out", reps=REPS)
    assert "**dmc/cheetah_run is left out of `all`**: c, d have no runs on it." in md
    assert "**Fewer than 5 runs**" in md
    assert "- **dmc/walker_run**: eval_policy (a: None | b: None | c: sample | d: None)" in md


def test_raw_returns_of_several_tasks_get_no_across_task_rows(tmp_path):
    for seed in range(2):
        write_run(tmp_path, "metaworld/door-open", "a", seed, [0, 800 + seed])
        write_run(tmp_path, "dmc/walker_run", "a", seed, [0, 100 + seed])
    md = compare([tmp_path], tmp_path / "out", normalize="raw", reps=REPS)
    assert "| all |" not in md and "different scales" in md and not (tmp_path / "out" / "profiles.png").exists()
    with pytest.raises(CompareError, match="--bounds sets min-max bounds"):
        compare([tmp_path], tmp_path / "out", normalize="raw", bounds={"dmc/walker_run": (0, 1000)}, reps=REPS)


def test_raw_returns_below_one_keep_three_decimals(tmp_path):
    for seed, reward in enumerate([0.0, 1 / 6, 1 / 3]):
        write_run(tmp_path, "gridworld/5", "none", seed, [0, reward])
    md = compare([tmp_path], tmp_path / "out", normalize="raw", reps=REPS)
    assert "| gridworld/5 | none | 3 | 0.167 [" in md, md  # the mean; one decimal would print 0.2


def test_meta_rl_runs_are_never_pooled_with_plain_runs_of_their_task(tmp_path):
    # A meta-RL run's score is its last rollout on test tasks, another quantity than a plain run's return.
    for seed in range(2):
        write_run(tmp_path, "gridworld/5", "none", seed, [0, 0.5])
        write_run(tmp_path, "gridworld/5", "none", seed + 10, [0, -2.0], extra="meta:\n  rollouts: 2\n")
    runs = load_runs([tmp_path])
    assert sorted({(r.task, r.seed) for r in runs}) == [("gridworld/5", 0), ("gridworld/5", 1),
                                                        ("gridworld/5@meta", 10), ("gridworld/5@meta", 11)]
    _, _, final = scores_of([tmp_path], normalize="raw")
    assert final["gridworld/5"]["none"].tolist() == [0.5, 0.5] and final["gridworld/5@meta"]["none"].tolist() == [-2, -2]


def test_a_dotted_group_by_key_splits_an_ablation_into_methods(tmp_path):
    for seed in range(4):
        horizon = 1 + seed % 2  # seeds 0, 2 at horizon 1; 1, 3 at horizon 2
        write_run(tmp_path, "dmc/walker_run", "srl", seed, [0, 100 * horizon + seed], extra=f"  horizon: {horizon}\n")
    pooled = compare([tmp_path], tmp_path / "pooled", reps=REPS)
    assert "**settings differ: aux.horizon (1 | 2)**" in pooled
    split = compare([tmp_path], tmp_path / "split", group_by=("aux", "aux.horizon"), reps=REPS)
    assert "| dmc/walker_run | srl+aux.horizon=2 | 2 | 1, 3 |" in split and "settings differ" not in split
    assert "Settings that differ between methods" not in split
    # A run without the key (another loss) keeps its plain label; a key no run has is a typo.
    write_run(tmp_path, "dmc/walker_run", "none", 0, [0, 50])
    mixed = compare([tmp_path], tmp_path / "mixed", group_by=("aux", "aux.horizon"), reps=REPS)
    assert "| dmc/walker_run | none | 1 | 0 |" in mixed and "| dmc/walker_run | srl+aux.horizon=1 | 2 | 0, 2 |" in mixed
    # Grouped by the dotted key alone, it is named by its group's option, not merged with other losses' runs.
    write_run(tmp_path, "dmc/walker_run", "dbc", 0, [0, 70])
    alone = compare([tmp_path], tmp_path / "alone", group_by=("aux.horizon",), reps=REPS)
    assert "| dmc/walker_run | aux=none | 1 | 0 |" in alone and "| dmc/walker_run | aux=dbc | 1 | 0 |" in alone
    assert "| dmc/walker_run | aux.horizon=1 | 2 | 0, 2 |" in alone and "duplicate" not in alone
    with pytest.raises(CompareError, match="no run's config.yaml has `aux.horizn`"):
        compare([tmp_path], tmp_path / "typo", group_by=("aux", "aux.horizn"), reps=REPS)


def test_cli_writes_the_report(tmp_path):
    sweep = tmp_path / "sweep"
    rng = np.random.default_rng(1)
    for task in ("dmc/reacher_hard", "dmc/walker_run"):
        for method, skill in (("srl", 800), ("dbc", 600)):
            for seed in range(5):
                write_run(sweep / "0", task, method, seed, list(skill * np.linspace(0, 1, 6) + rng.normal(0, 30, 6)))
    proc = subprocess.run([sys.executable, "-m", "srl.compare", str(sweep), "--reps", str(REPS)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    out = sweep / "compare"
    for name in ("summary.md", "summary.csv", "curves.png", "profiles.png"):
        assert (out / name).stat().st_size > 0
    assert "## Aggregate scores" in proc.stdout and "## Probability of improvement" in proc.stdout
    tidy = pd.read_csv(out / "summary.csv")
    assert list(tidy.columns) == ["task", "method", "metric", "value", "lo", "hi"]
    assert {"mean", "median", "iqm", "optimality_gap", "prob_improvement_over_dbc"} <= set(tidy.metric)
    poi = tidy[(tidy.task == "all") & (tidy.metric == "prob_improvement_over_dbc")].iloc[0]
    assert poi.method == "srl" and poi.lo <= poi.value <= poi.hi and poi.value > 0.9


def test_cli_reports_missing_runs(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "srl.compare", str(tmp_path)], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode != 0
    assert "no runs found" in proc.stderr and "config.yaml" in proc.stderr and "Traceback" not in proc.stderr


def stats_poi(final):
    from srl.compare.stats import probability_of_improvement

    return probability_of_improvement(final, reps=REPS)


def test_probability_of_improvement_counts_rounding_noise_as_a_tie():
    from srl.compare.stats import probability_of_improvement

    # -1.6857142857142855 and -1.6857142857142857: one mean of seven returns, summed in two orders.
    x, y = np.array([-1.45, -1.6857142857142855]), np.array([-1.6857142857142857, -1.84])
    row = probability_of_improvement({"t": {"a": x, "b": y}}, reps=REPS).query("task == 't' and x == 'a'").iloc[0]
    assert row.value == pytest.approx((3 + 0.5) / 4)  # three of the four pairs won, one tied


def test_reverse_pairs_keep_their_ci_around_the_value():
    from srl.compare.stats import probability_of_improvement

    # Overlapping scores: P(a > b) is strictly between 0 and 1 on most resamples, so every CI has width.
    final = {"t": {"a": np.array([0.1, 0.4, 0.5, 0.7, 0.9]), "b": np.array([0.2, 0.3, 0.45, 0.6, 0.65])}}
    poi = probability_of_improvement(final, reps=REPS)
    assert len(poi) == 4  # (t, all) × (a over b, b over a)
    assert (poi.lo < poi.hi).all()
    assert ((poi.lo <= poi.value + 1e-12) & (poi.value <= poi.hi + 1e-12)).all()
    forward, reverse = (poi.query(f"task == 't' and x == '{x}'").iloc[0] for x in ("a", "b"))
    # P(b > a) = 1 − P(a > b) on every resample: the reverse CI is the forward one mirrored, lo from 1 − hi.
    assert (reverse.value, reverse.lo, reverse.hi) == pytest.approx((1 - forward.value, 1 - forward.hi,
                                                                     1 - forward.lo))


def test_the_bootstrap_seed_sets_the_cis():
    from srl.compare.stats import probability_of_improvement

    final = {"t": {"a": np.array([0.1, 0.4, 0.5, 0.7, 0.9]), "b": np.array([0.2, 0.3, 0.45, 0.6, 0.65])}}

    def cis(table: pd.DataFrame) -> np.ndarray:
        return table[["lo", "hi"]].to_numpy()

    agg = {seed: cis(aggregate(final, reps=REPS, seed=seed)) for seed in (0, 1)}
    np.testing.assert_array_equal(cis(aggregate(final, reps=REPS, seed=0)), agg[0])  # reproducible
    assert not np.allclose(agg[0], agg[1], equal_nan=True)  # another seed, other resamples
    poi = {seed: cis(probability_of_improvement(final, reps=REPS, seed=seed)) for seed in (0, 1)}
    np.testing.assert_array_equal(cis(probability_of_improvement(final, reps=REPS, seed=0)), poi[0])
    assert not np.allclose(poi[0], poi[1])


def test_probability_of_improvement_over_all_tasks_is_the_mean_of_the_tasks():
    from srl.compare.stats import probability_of_improvement

    # a beats b on every run pair of t1 and t2 (PoI 1) and loses every one on t3 (PoI 0).
    a, b = np.array([0.8, 0.9, 1.0]), np.array([0.1, 0.2, 0.3])
    final = {"t1": {"a": a, "b": b}, "t2": {"a": a, "b": b}, "t3": {"a": b, "b": a}}
    poi = probability_of_improvement(final, reps=REPS).set_index(["task", "x"]).value
    assert [poi[(t, "a")] for t in ("t1", "t2", "t3")] == [1, 1, 0]
    assert poi[("all", "a")] == pytest.approx(2 / 3)  # the mean of 1, 1, 0 (their median would be 1)
    assert poi[("all", "b")] == pytest.approx(1 / 3)


def test_performance_profile_is_the_fraction_of_runs_above_each_tau():
    from srl.compare.stats import performance_profiles

    final = {"t": {"a": np.array([0.2, 0.4, 0.6, 0.8])}}
    taus = np.array([0.1, 0.5, 0.7])  # not symmetric: a reversed order gives another profile
    profiles, cis = performance_profiles(final, taus, reps=REPS)
    np.testing.assert_allclose(profiles["a"], [1.0, 0.5, 0.25])  # 4, 2 and 1 of the 4 runs score above τ
    assert cis["a"].shape == (2, 3)


def test_tau_range_covers_scores_outside_the_unit_interval():
    from srl.compare.stats import tau_range

    inside = {"t": {"a": np.array([0.2, 0.6]), "b": np.array([0.3])}}
    np.testing.assert_allclose(tau_range(inside, unit=True, num=5), np.linspace(0, 1, 5))
    # A normalised score past the bounds (a run above the max return): the profile must still reach it.
    outside = {"t": {"a": np.array([0.2, 1.5]), "b": np.array([-0.25])}}
    np.testing.assert_allclose(tau_range(outside, unit=True, num=5), np.linspace(-0.25, 1.5, 5))
    np.testing.assert_allclose(tau_range(inside, unit=False, num=3), [0.2, 0.4, 0.6])  # raw: the scores' range
