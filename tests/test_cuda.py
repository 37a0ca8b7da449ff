"""The CUDA paths against the CPU: plain convs, an update, each loss in both precisions, pinned replay
batches, a GPU run read back on a CPU. test_precision.py checks bf16 and compile on the GPU too.

Skipped where torch sees no CUDA device, as on CI; on a GPU machine:
`python -m pytest -q tests/test_cuda.py tests/test_precision.py`.
"""
import copy
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import srl.agent as agent_module
from srl.bench import bench_agent
from srl.losses import REGISTRY as AUX_LOSSES
from srl.nets import conv_relu
from srl.replay import ReplayBuffer, ReplayLoader
from test_precision import agent, batch, frozen_update

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def exact_fp32():
    """fp32 matmuls and convs as fp32 (not TF32), so CPU and GPU results are comparable at 1e-4."""
    saved = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    yield
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = saved


@pytest.mark.parametrize("stride", [1, 2])
def test_cuda_conv_relu_matches_the_fused_cpu_path(stride, exact_fp32):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(4, 9, 21, 21, generator=g).contiguous(memory_format=torch.channels_last)
    w, b = 0.2 * torch.randn(32, 9, 3, 3, generator=g), torch.randn(32, generator=g)
    grad_out = torch.randn(4, 32, (21 - 3) // stride + 1, (21 - 3) // stride + 1, generator=g)
    results = []
    for device in ("cpu", "cuda"):
        inputs = [t.to(device).requires_grad_() for t in (x, w, b)]
        out = conv_relu(*inputs, stride)
        results.append([out, *torch.autograd.grad(out, inputs, grad_out.to(device))])
    for cpu, cuda in zip(*results):
        torch.testing.assert_close(cuda.cpu(), cpu, rtol=1e-4, atol=1e-4)


def test_fp32_update_on_cuda_matches_cpu(monkeypatch, exact_fp32):
    """Same weights and batch, augmentation off and σ = 1e-6, so the two devices' RNGs do not matter."""
    monkeypatch.setattr(agent_module, "random_shift", lambda obs: obs)
    cpu, cuda = agent(device="cpu", stddev=1e-6), agent(device="cuda", stddev=1e-6)
    m_cpu, m_cuda = frozen_update(cpu, batch(16)), frozen_update(cuda, batch(16, device="cuda"))
    for key in ("critic_loss", "actor_loss", "critic_target_q", "critic_q"):
        assert m_cuda[key] == pytest.approx(m_cpu[key], rel=1e-4, abs=1e-6), key
    for name in ("encoder", "critic", "actor"):
        for (pname, p), q in zip(getattr(cpu, name).named_parameters(), getattr(cuda, name).parameters()):
            torch.testing.assert_close(q.grad.cpu(), p.grad, rtol=1e-3, atol=1e-5, msg=f"{name}.{pname}")


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
@pytest.mark.parametrize("aux", sorted(AUX_LOSSES))
def test_updates_on_cuda_train_and_stay_there(aux, precision):
    learner, data = bench_agent(aux, precision, batch_size=16, device="cuda")
    before = {name: copy.deepcopy(module.state_dict()) for name, module in learner.modules().items()}
    for step in range(3):
        metrics = learner.update(data, step=step, log=True)
    assert learner.skipped_updates == 0
    assert all(np.isfinite(value) for value in metrics.values())
    for name, module in learner.modules().items():
        state = module.state_dict()
        assert all(t.device.type == "cuda" for t in state.values()), name
        if name in ("encoder", "actor", "critic"):
            assert any(not torch.equal(t, before[name][k]) for k, t in state.items()), f"{name} did not move"
    assert learner.encoder.convs[0].weight.is_contiguous(memory_format=torch.channels_last)


def test_replay_loader_gives_cuda_batches():
    replay = ReplayBuffer(400, (3, 8, 8), 2, frame_stack=3, nstep=3, discount=0.99)
    rng = np.random.default_rng(0)
    for _ in range(2):
        replay.add_first(rng.integers(0, 256, (3, 8, 8), dtype=np.uint8))
        for t in range(30):
            replay.add(rng.uniform(-1, 1, 2).astype(np.float32), float(t), 1.0,
                       rng.integers(0, 256, (3, 8, 8), dtype=np.uint8))
        replay.end_episode()
    loader = ReplayLoader(replay, batch_size=8, seed=0, device="cuda", prefetch=2)
    sampled = next(iter(loader))
    loader.close()
    assert all(value.device.type == "cuda" for value in sampled.values())
    assert sampled["obs"].shape == (8, 9, 8, 8) and sampled["obs"].dtype == torch.uint8


def test_a_cuda_run_evaluates_on_the_cpu(tmp_path):
    """train.py device=cuda (bf16, compiled), then eval.py device=cpu on its checkpoint."""
    run_dir = tmp_path / "r"
    tiny = ["task=gridworld/5", "task.image_size=32", "agent.batch_size=16", "agent.num_seed_frames=100",
            "agent.num_expl_steps=50", "num_eval_episodes=1", "save_video=false", f"hydra.run.dir={run_dir}"]
    train = subprocess.run([sys.executable, "train.py", *tiny, "device=cuda", "precision=bf16", "compile=true",
                            "num_train_frames=300"], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert train.returncode == 0, train.stderr[-3000:]
    evaluate = subprocess.run([sys.executable, "eval.py", f"checkpoint={run_dir / 'checkpoint.pt'}", "episodes=2",
                               "device=cpu"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert evaluate.returncode == 0, evaluate.stderr[-3000:]
    summary = json.loads(evaluate.stdout[evaluate.stdout.index("{"):])
    assert summary["episodes"] == 2 and np.isfinite(summary["episode_reward"])


def test_checkpoint_rng_state_resumes_the_cuda_generators(tmp_path):
    from srl.checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state

    torch.randn(1, device="cuda")  # CUDA in use, as in a GPU run
    save_checkpoint(tmp_path / "c.pt", {"rng": rng_state(torch.device("cuda"))})
    drawn = torch.randn(8, device="cuda")
    torch.cuda.manual_seed_all(123)  # a resumed process starts from its seed
    state = load_checkpoint(tmp_path / "c.pt")["rng"]
    assert isinstance(state["cuda"], torch.Tensor)
    set_rng_state(state, torch.device("cuda"))
    torch.testing.assert_close(torch.randn(8, device="cuda"), drawn)
