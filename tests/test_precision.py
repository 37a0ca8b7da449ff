"""Numerics of the fast paths: fused conv+ReLU, fused Adam, and bf16 autocast against fp32 on one batch.

Stated tolerance for bf16 (8-bit mantissa, fp32 master weights, losses and targets): from the same weights and
the same batch, the critic and actor losses and the bootstrap target agree with fp32 within 1% relative error,
and the gradients of every network (encoder, critic, actor), flattened, have cosine similarity >= 0.99 and
norms within 10%, with Q values near 0 (initialisation) and near 20 (a trained critic). Measured: losses within
0.25%, cosines >= 0.996, norms within 2%, at either scale. With the heads' output layers in bf16 too, Q near 20
gave a 14% critic-loss error and an actor-gradient cosine of 0.93 (norm 1.34).
"""
import copy

import pytest
import torch
import torch.nn.functional as F
from torch.utils._python_dispatch import TorchDispatchMode

import srl.agent as agent_module
from srl.agent import DrQV2Agent
from srl.config import AgentConfig, DrMConfig, DynamicsConfig, TaskConfig, TrainConfig
from srl.losses import REGISTRY
from srl.nets import Critic, conv_relu


@pytest.mark.parametrize("stride", [1, 2])
def test_fused_conv_relu_matches_conv_then_relu(stride):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(4, 9, 21, 21, generator=g).contiguous(memory_format=torch.channels_last).requires_grad_()
    w = (0.2 * torch.randn(32, 9, 3, 3, generator=g)).requires_grad_()
    b = torch.randn(32, generator=g).requires_grad_()
    grad_out = torch.randn(4, 32, (21 - 3) // stride + 1, (21 - 3) // stride + 1, generator=g)
    ours = conv_relu(x, w, b, stride)
    ref = F.relu(F.conv2d(x, w, b, stride=stride))
    torch.testing.assert_close(ours, ref, rtol=1e-5, atol=1e-5)
    for got, want in zip(torch.autograd.grad(ours, (x, w, b), grad_out), torch.autograd.grad(ref, (x, w, b), grad_out)):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("onednn_bf16", [True, False])
def test_bf16_conv_relu_runs_where_onednn_has_no_bf16(monkeypatch, onednn_bf16):
    import srl.nets as nets

    if onednn_bf16 and not torch.ops.mkldnn._is_mkldnn_bf16_supported():
        pytest.skip("this CPU's oneDNN has no bf16 convolution")
    fused = nets._fused_conv_relu

    def avx2_only(x, *args):  # what oneDNN does on an AVX2-only CPU (e.g. AMD Zen 3): a bf16 input is refused
        if not onednn_bf16 and x.dtype == torch.bfloat16:
            raise RuntimeError("mkldnn_convolution: bf16 path needs the cpu support avx512bw, avx512vl and avx512dq")
        return fused(x, *args)

    monkeypatch.setattr(nets, "_fused_conv_relu", avx2_only)
    monkeypatch.setattr(nets, "_ONEDNN_BF16", onednn_bf16)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 9, 11, 11, generator=g).bfloat16().requires_grad_()
    w = (0.2 * torch.randn(8, 9, 3, 3, generator=g)).requires_grad_()
    b = torch.randn(8, generator=g).requires_grad_()
    ours = conv_relu(x, w, b, 2)
    ref = F.relu(F.conv2d(x.float(), w, b, stride=2))
    assert ours.dtype == torch.bfloat16
    torch.testing.assert_close(ours.float(), ref, rtol=2e-2, atol=2e-2)
    grads = torch.autograd.grad(ours.float().sum(), (x, w, b))
    for got, want in zip(grads, torch.autograd.grad(ref.sum(), (x, w, b))):
        torch.testing.assert_close(got.float(), want.float(), rtol=3e-2, atol=3e-2)


class ConvBackwardMasks(TorchDispatchMode):
    """Records the output mask (input, weight, bias) of every convolution_backward call."""

    def __init__(self) -> None:
        super().__init__()
        self.masks: list[list[bool]] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func is torch.ops.aten.convolution_backward.default:
            self.masks.append(list(args[-1]))
        return func(*args, **(kwargs or {}))


def test_fused_conv_relu_skips_the_image_gradient():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 9, 9, 9, generator=g)  # an image: no gradient wanted
    w = torch.randn(4, 9, 3, 3, generator=g, requires_grad=True)
    b = torch.zeros(4, requires_grad=True)
    grad_out = torch.randn(2, 4, 7, 7, generator=g)
    with ConvBackwardMasks() as seen:
        got = torch.autograd.grad(conv_relu(x, w, b, 1), (w, b), grad_out)
    # Autograd would drop an image gradient that was computed anyway: the kernel must not be asked for it.
    assert seen.masks == [[False, True, True]]
    want = torch.autograd.grad(F.relu(F.conv2d(x, w, b)), (w, b), grad_out)
    for g_ours, g_ref in zip(got, want):
        torch.testing.assert_close(g_ours, g_ref, rtol=1e-4, atol=1e-4)


# The GPU variants run where torch sees CUDA (tests/test_cuda.py has the rest of the GPU checks).
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(),
                                                                reason="needs a CUDA device"))]


def agent(image: int = 84, device: str = "cpu", stddev: float = 0.1) -> DrQV2Agent:
    """Weights are initialised on the CPU, then moved: the same agent on every device."""
    torch.manual_seed(0)
    cfg = AgentConfig(batch_size=32, num_expl_steps=0)
    task = TaskConfig(name="dmc/test", stddev_init=stddev, stddev_final=stddev)
    return DrQV2Agent((9, image, image), 2, cfg, REGISTRY["none"][0](), task, DynamicsConfig(), torch.device(device))


def batch(b: int = 32, image: int = 84, device: str = "cpu") -> dict:
    g = torch.Generator().manual_seed(1)
    data = {"obs": torch.randint(0, 256, (b, 9, image, image), generator=g, dtype=torch.uint8),
            "next_obs": torch.randint(0, 256, (b, 9, image, image), generator=g, dtype=torch.uint8),
            "action": torch.rand(b, 2, generator=g) * 2 - 1,
            "reward": torch.rand(b, 1, generator=g),
            "discount": torch.full((b, 1), 0.97)}
    return {key: value.to(device) for key, value in data.items()}


def frozen_update(a: DrQV2Agent, data: dict) -> dict[str, float]:
    """One update with learning rate 0: losses as metrics, gradients left on the parameters, weights unchanged."""
    for opt in a.optimizers().values():
        for group in opt.param_groups:
            group["lr"] = 0.0
    torch.manual_seed(2)  # the same augmentation and policy noise for both precisions (CUDA's generator too)
    return a.update(data, step=10**6, log=True)


def flat_grad(module: torch.nn.Module) -> torch.Tensor:
    return torch.cat([p.grad.flatten() for p in module.parameters()])


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("q_scale", [0.0, 20.0])
def test_bf16_losses_and_gradients_match_fp32(q_scale, device):
    fp32 = agent(device=device)
    with torch.no_grad():  # Q ≈ q_scale, and the TD target too (reward ≈ (1 − γ) q_scale)
        for q in (fp32.critic.q1, fp32.critic.q2, fp32.critic_target.q1, fp32.critic_target.q2):
            q[-1].bias += q_scale
    bf16 = copy.deepcopy(fp32)
    bf16.precision = "bf16"
    data = batch(device=device)
    data["reward"] = 0.2 * data["reward"] + 0.03 * q_scale
    m32, m16 = frozen_update(fp32, data), frozen_update(bf16, data)
    for key in ("critic_loss", "actor_loss", "critic_target_q"):
        assert m16[key] == pytest.approx(m32[key], rel=0.01), key
    for name in ("encoder", "critic", "actor"):
        g32, g16 = flat_grad(getattr(fp32, name)), flat_grad(getattr(bf16, name))
        assert F.cosine_similarity(g32, g16, dim=0) >= 0.99, name
        assert g16.norm() == pytest.approx(g32.norm().item(), rel=0.10), name


def test_q_heads_output_fp32_under_bf16_autocast():
    """Q near 20 under autocast: fp32 output layers keep it within 0.01 of fp32 (bf16 outputs were 0.06 off)."""
    torch.manual_seed(0)
    critic = Critic(repr_dim=16, action_dim=2, feature_dim=8, hidden_dim=64, context_dim=4)
    with torch.no_grad():
        for q in (critic.q1, critic.q2):
            q[-1].bias += 20.0
    z, action, context = torch.randn(32, 8), torch.rand(32, 2) * 2 - 1, torch.randn(32, 4)
    with torch.no_grad():
        want = critic.heads(z, action, context)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            got = critic.heads(z, action, context)
    for q_got, q_want in zip(got, want):
        assert q_got.dtype == torch.float32
        torch.testing.assert_close(q_got, q_want, rtol=0.0, atol=0.01)


def test_fused_adam_matches_reference_adam(monkeypatch):
    fused = agent(image=32)
    monkeypatch.setattr(agent_module, "make_adam", lambda params, lr: torch.optim.Adam(params, lr=lr))
    reference = agent(image=32)
    assert fused.critic_opt.defaults["fused"] and not reference.critic_opt.defaults["fused"]
    data = batch(16, 32)
    for i in range(3):
        for a in (fused, reference):
            torch.manual_seed(i)
            a.update(data, step=10**6)
    for name in ("encoder", "actor", "critic"):
        for p, q in zip(getattr(fused, name).parameters(), getattr(reference, name).parameters()):
            torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("device", DEVICES)
def test_compiled_networks_match_eager(device):
    """compile=true: the same losses, gradients and state_dict keys as eager (a checkpoint loads into either)."""
    eager = agent(image=32, device=device)
    compiled = copy.deepcopy(eager)
    compiled.compile()
    assert compiled.critic.q1._compiled_call_impl is not None  # the option reached the networks
    for name, module in eager.modules().items():
        assert compiled.modules()[name].state_dict().keys() == module.state_dict().keys(), name
    data = batch(8, 32, device)
    m_eager, m_compiled = frozen_update(eager, data), frozen_update(compiled, data)
    for key in ("critic_loss", "actor_loss", "critic_target_q"):
        assert m_compiled[key] == pytest.approx(m_eager[key], rel=1e-4), key
    for name in ("encoder", "critic", "actor"):
        torch.testing.assert_close(flat_grad(getattr(compiled, name)), flat_grad(getattr(eager, name)),
                                   rtol=1e-3, atol=1e-5)


def test_compile_is_refused_with_drm():
    with pytest.raises(ValueError, match="compile=True is invalid.*agent=drm"):
        TrainConfig(agent=DrMConfig(), aux={"name": "none"}, task=TaskConfig(name="gridworld/5", reward_mode="sparse"),
                    belief={"name": "none"}, imagine={"name": "none"}, compile=True)


@pytest.mark.parametrize("amx, avx512_bf16, machine, device, gpu_bf16, warns", [
    (False, False, "x86_64", "cpu", True, True),
    (True, False, "x86_64", "cpu", False, False),
    (False, True, "x86_64", "cpu", False, False),
    (False, False, "aarch64", "cpu", False, False),  # no such probes there: nothing to say
    (False, False, "x86_64", "cuda", True, False),  # Ampere or later: the CPU's units do not matter
    (True, True, "x86_64", "cuda", False, True),  # a V100: bf16 only emulated
])
def test_bf16_where_it_is_emulated_is_warned_of(monkeypatch, amx, avx512_bf16, machine, device, gpu_bf16, warns):
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16)
    monkeypatch.setattr(agent_module.platform, "machine", lambda: machine)
    # Native support only: with emulation counted, torch says yes on any GPU.
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda including_emulation=True: gpu_bf16 or
                        including_emulation)
    message = agent_module.emulated_bf16_warning("bf16", torch.device(device))
    assert (message is not None) == warns
    assert message is None or "precision=fp32" in message
    if device == "cpu" and warns:  # AVX512 alone emulates bf16 at about a third of fp32's speed; AVX2 far slower
        for avx512, slower in ((True, "about 3x"), (False, "over 10x")):
            monkeypatch.setattr(torch.cpu, "_is_avx512_supported", lambda: avx512)
            assert slower in agent_module.emulated_bf16_warning("bf16", torch.device(device))
    assert agent_module.emulated_bf16_warning("fp32", torch.device(device)) is None
