"""srl.bench as a user runs it: its FLOP counts, timing rows (timings are not asserted), the device it names."""
import subprocess
import sys

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from srl import bench


def test_encoder_flops_match_the_conv_formula():
    # The encoder's convolutions run fused with their ReLU (a mkldnn op the counter needs a formula for).
    # 2 FLOPs per multiply-add: 9→32 channels 3×3 stride 2 (84→41), then three 32→32 3×3 (41→39→37→35).
    per_image = 2 * (41 * 41 * 32 * 9 * 9 + 32 * 32 * 9 * (39**2 + 37**2 + 35**2))
    agent, batch = bench.bench_agent("none", "fp32", 2, "cpu")
    with torch.no_grad(), FlopCounterMode(display=False, custom_mapping=bench._FLOP_FORMULAS) as counter:
        agent.encoder(batch["obs"])
    assert counter.get_total_flops() == 2 * per_image


def test_matmul_peak_stops_doubling_the_size_past_its_time_budget(monkeypatch):
    # One emulated 2048² bf16 matmul takes a minute on an AVX2-only CPU: the peak must not wait for it.
    sizes, randn = [], torch.randn
    monkeypatch.setattr(torch, "randn", lambda n, m, **kw: sizes.append(n) or randn(n, m, **kw))
    assert bench.matmul_peak(torch.float32, n=1024, reps=1, budget_s=0.0) > 0
    assert sizes == [256, 256]
    sizes.clear()
    bench.matmul_peak(torch.float32, n=1024, reps=1, budget_s=1e9)
    assert sizes == [256, 256, 512, 512, 1024, 1024]


def test_time_updates_row_on_cpu():
    row = bench.time_updates("none", "fp32", batch_size=8, updates=2, warmup=1, device="cpu")
    assert 0 < row["min_s"] <= row["median_s"]
    assert row["peak_device_mib"] is None  # only a CUDA device has its own memory to report


def test_conv_layers_rows_follow_the_encoder_with_hand_computed_flops():
    rows, share = bench.conv_layers("fp32", batch_size=2, rounds=2)
    assert [(r["in"], r["out"]) for r in rows] == [([9, 84, 84], [32, 41, 41]), ([32, 41, 41], [32, 39, 39]),
                                                   ([32, 39, 39], [32, 37, 37]), ([32, 37, 37], [32, 35, 35])]
    # Forward: 2 FLOPs per multiply-add, 2 images. Backward: weight gradient, plus the input's after the image.
    assert rows[0]["forward_flop"] == 2 * 2 * 41 * 41 * 32 * 9 * 9 == rows[0]["backward_flop"]
    assert rows[3]["forward_flop"] == 2 * 2 * 35 * 35 * 32 * 32 * 9 == rows[3]["backward_flop"] // 2
    assert all(r["forward_s"] > 0 and r["backward_s"] > 0 for r in rows) and share > 0
    out = subprocess.run([sys.executable, "-m", "srl.bench", "convs", "--precision", "bf16", "--batch", "2"],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.count("| bf16 |") == 4
    assert "bf16, batch 2: one update's convolutions take" in out.stdout
    assert "of an aux=none update (median over rounds); matmul peak" in out.stdout


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a torch build without CUDA")
@pytest.mark.parametrize("command", [[], ["convs"]])
def test_cuda_without_a_cuda_build_fails_clearly(command):
    out = subprocess.run([sys.executable, "-m", "srl.bench", *command, "--device", "cuda"], capture_output=True,
                         text=True)
    assert out.returncode == 2
    assert "sees no CUDA device" in out.stderr and "--device cpu" in out.stderr


@pytest.mark.parametrize("args,message", [
    (["--aux", "none,bisim"], "--aux bisim: not a loss; the losses are none, srl,"),
    (["--precision", "fp16"], "--precision fp16: not fp32 or bf16"),
    (["--batch", "0"], "--batch 0: must be a positive integer"),
    (["--env-task", "dmc/walker_wlak"], "--env-task: unknown task 'dmc/walker_wlak'. Did you mean: dmc/walker_walk,"),
    (["convs", "--precision", "int8"], "--precision int8: not fp32 or bf16"),
    (["fidelity", "--seeds", "a,b"], "--seeds a,b: must be comma-separated integers"),
])
def test_bad_arguments_are_refused_before_anything_is_measured(args, message):
    out = subprocess.run([sys.executable, "-m", "srl.bench", *args], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and message in out.stderr and not out.stdout, out.stderr  # no matmul peak printed


def test_a_failed_measurement_shows_its_own_error():
    with pytest.raises(SystemExit, match=r"(?s)time_updates\(.*\) failed in its own interpreter:\n.*KeyError: 'bisim'"):
        bench.isolated("time_updates", aux="bisim", precision="fp32", batch_size=2, updates=1, warmup=0, device="cpu")


def test_quick_keeps_what_the_command_line_sets_and_benches_a_meta_rl_family_without_a_reference():
    """--quick shortens the defaults only: --e2e-frames 0 still skips the end-to-end run, --precision still holds.
    dmc/cheetah_vel is no dm_control task, so there is no DrQ-v2 loop to run beside it: srl's env alone."""
    out = subprocess.run([sys.executable, "-m", "srl.bench", "--quick", "--env-task", "dmc/cheetah_vel", "--env-steps",
                          "10", "--e2e-frames", "0", "--aux", "none", "--precision", "fp32", "--batch", "2",
                          "--updates", "1", "--warmup", "0"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    rows = [line for line in out.stdout.splitlines() if line.startswith("| none |")]
    assert len(rows) == 1 and "| fp32 | 2 |" in rows[0]
    assert "end-to-end" not in out.stdout
    assert "env frames/s dmc/cheetah_vel" in out.stdout and "render.fast=true" in out.stdout
    assert "reference" not in out.stdout


@pytest.mark.parametrize("fp32, bf16, faster", [(272.0, 32.0, "fp32"), (300.0, 1500.0, "bf16")])
def test_quick_runs_end_to_end_in_the_precision_with_the_faster_matmul(monkeypatch, capsys, fp32, bf16, faster):
    """bf16 is emulated on a CPU without AMX or AVX512-BF16 (matmuls 8x slower than fp32): --quick measures, picks."""
    row = dict(aux="none", batch=2, compiled=False, median_s=1.0, iqr_s=0.0, warmup_s=0.0, gflop=1.0, gflops=1.0,
               peak_rss_mib=1.0, peak_device_mib=None)
    monkeypatch.setattr(bench, "isolated", lambda function, **kw: {**row, "precision": kw["precision"]}
                        if function == "time_updates" else {"none": 1.0})
    monkeypatch.setattr(bench, "matmul_peak", lambda dtype, device: fp32 if dtype == torch.float32 else bf16)
    monkeypatch.setattr(bench, "keep_freed_memory", lambda: False)
    ran = []
    monkeypatch.setattr(bench, "end_to_end_fps", lambda task, frames, batch, precision, *a: ran.append(precision)
                        or (1.0, 1.0))
    monkeypatch.setattr(sys, "argv", ["srl.bench", "--quick", "--env-steps", "0", "--env-task", "gridworld/7",
                                      "--aux", "none", "--batch", "2"])
    bench.main()
    assert ran == [faster]
    assert f"gridworld/7 batch 2 {faster} " in capsys.readouterr().out


@pytest.mark.parametrize("compile, cells", [("on", ["–"]), ("both", ["1.00x", "0.50x"])])
def test_vs_eager_is_a_dash_without_an_eager_row(monkeypatch, capsys, compile, cells):
    def isolated(function, **kw):
        if function != "time_updates":
            return {"none": 1.0}
        return dict(aux="none", precision="fp32", batch=2, compiled=kw["compiled"], median_s=0.5 if kw["compiled"]
                    else 1.0, iqr_s=0.0, warmup_s=0.0, gflop=1.0, gflops=1.0, peak_rss_mib=1.0, peak_device_mib=None)

    monkeypatch.setattr(bench, "isolated", isolated)
    monkeypatch.setattr(bench, "matmul_peak", lambda dtype, device: 100.0)
    monkeypatch.setattr(bench, "keep_freed_memory", lambda: False)
    monkeypatch.setattr(sys, "argv", ["srl.bench", "--compile", compile, "--precision", "fp32", "--aux", "none",
                                      "--env-steps", "0", "--e2e-frames", "0"])
    bench.main()
    rows = [line.split(" | ") for line in capsys.readouterr().out.splitlines() if line.startswith("| none | fp32")]
    assert [row[7] for row in rows] == cells  # the "vs eager" column


def test_env_bench_help_describes_it_and_runs_nothing():
    out = subprocess.run([sys.executable, "-m", "srl.envs.bench", "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "usage: python -m srl.envs.bench" in out.stdout
    assert "No options" in " ".join(out.stdout.split())
    assert "frames/s)" not in out.stdout  # the table's header: no benchmark ran


def test_end_to_end_fps_spans_the_episode_ends_after_the_seed_phase(monkeypatch):
    # Episode ends at frames 500 (seed phase), 1000, 1500, 2000: 1000 trained frames in 80 - 30 s, not the mean of
    # the episodes' own rates, and not the seed phase's.
    rows = [{"frame": str(f), "total_time": str(t), "fps": "99"} for f, t in ((500, 5), (1000, 30), (1500, 50),
                                                                                (2000, 80))]
    monkeypatch.setattr(bench, "_train", lambda tmp, overrides: (rows, 123.0))
    assert bench.end_to_end_fps("dmc/walker_walk", 1000, 8, "fp32", seed_frames=1000) == (20.0, 123.0)
    with pytest.raises(RuntimeError, match="fewer than two episode ends after the 2000 seed frames"):
        bench.end_to_end_fps("dmc/walker_walk", 1000, 8, "fp32", seed_frames=2000)


def test_train_reports_its_own_childs_peak_rss(tmp_path, monkeypatch):
    # A child that held 900 MB, then a "training run" of 600 MB: the run's peak, not the largest child's so far.
    touch = "b = bytearray({} * 2**20); b[::4096] = b'x' * len(b[::4096])\n"
    subprocess.run([sys.executable, "-c", touch.format(900)], check=True)
    script = tmp_path / "train.py"
    script.write_text("import os, sys\n"
                      "d = [a.split('=', 1)[1] for a in sys.argv if a.startswith('hydra.run.dir=')][0]\n"
                      "os.makedirs(d)\nopen(os.path.join(d, 'train.csv'), 'w').write('frame,total_time\\n1,1\\n')\n"
                      + touch.format(600))
    monkeypatch.setattr(bench, "ROOT", tmp_path)
    rows, rss = bench._train(str(tmp_path), [])
    assert rows == [{"frame": "1", "total_time": "1"}] and 600 < rss < 850, rss
