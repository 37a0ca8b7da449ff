"""srl.bench as a user runs it: its FLOP count, a timing row (timings are not asserted), the device it names."""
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


def test_time_updates_row_on_cpu():
    row = bench.time_updates("none", "fp32", batch_size=8, updates=2, warmup=1, device="cpu")
    assert 0 < row["min_s"] <= row["median_s"]
    assert row["peak_device_mib"] is None  # only a CUDA device has its own memory to report


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a torch build without CUDA")
def test_cuda_without_a_cuda_build_fails_clearly():
    out = subprocess.run([sys.executable, "-m", "srl.bench", "--device", "cuda"], capture_output=True, text=True)
    assert out.returncode == 2
    assert "sees no CUDA device" in out.stderr and "--device cpu" in out.stderr
