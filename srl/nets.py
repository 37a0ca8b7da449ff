"""DrQ-v2 networks (SPEC §1): shift augmentation, conv encoder, actor, twin critic, truncated-normal policy."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def shift_crop(obs: Tensor, shift: Tensor, pad: int) -> Tensor:
    """Crop of the replicate-padded image at integer offsets shift (B, 2) = (dx, dy) in [0, 2·pad]; stays uint8, in
    channels_last (the layout the encoder reads)."""
    b, c, h, w = obs.shape
    rows = (torch.arange(h, device=obs.device) + shift[:, 1:2] - pad).clamp(0, h - 1)  # (B, H)
    cols = (torch.arange(w, device=obs.device) + shift[:, 0:1] - pad).clamp(0, w - 1)  # (B, W)
    pixel = (torch.arange(b, device=obs.device)[:, None, None] * (h * w) + rows[:, :, None] * w + cols[:, None, :])
    # Whole pixels (C bytes) from an NHWC copy, rather than single bytes gathered in NCHW and then changed to NHWC
    # by the encoder: with the encoder's float conversion, 25 against 33 ms at batch 256, 9 channels (paired).
    nhwc = obs.permute(0, 2, 3, 1).reshape(b * h * w, c)
    return nhwc.index_select(0, pixel.flatten()).view(b, h, w, c).permute(0, 3, 1, 2)


def random_shift(obs: Tensor, pad: int = 4) -> Tensor:
    """DrQ random shift: an independent integer offset per sample (no grid_sample needed for integer shifts)."""
    shift = torch.randint(0, 2 * pad + 1, (obs.shape[0], 2), device=obs.device)
    return shift_crop(obs, shift, pad)


def orthogonal_init(m: nn.Module) -> None:
    if isinstance(m, nn.Linear):
        nn.init.orthogonal_(m.weight.data)
        nn.init.zeros_(m.bias.data)
    elif isinstance(m, nn.Conv2d):
        nn.init.orthogonal_(m.weight.data, nn.init.calculate_gain("relu"))
        nn.init.zeros_(m.bias.data)


class _ConvReLU(torch.autograd.Function):
    """relu(conv2d(x, W, b)) as one oneDNN primitive with ReLU as a post-op (CPU, no padding); saves what conv and
    ReLU would save: input, weight and the output."""

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, bias: Tensor, stride: int) -> Tensor:
        # Unfused, the ReLU is one more full read and write of every activation, forward and backward; fused, only the
        # backward's mask pass remains.
        y = _fused_conv_relu(x, weight, bias, stride)
        ctx.save_for_backward(x, weight, y)
        ctx.stride = stride
        return y

    @staticmethod
    def backward(ctx, grad_y: Tensor):
        x, weight, y = ctx.saved_tensors
        grad_pre = torch.ops.aten.threshold_backward(grad_y, y, 0)
        # needs_input_grad[0] is False for the first conv (its input is the image): no input gradient computed.
        grad_x, grad_w, grad_b = torch.ops.aten.convolution_backward(
            grad_pre, x, weight, [weight.shape[0]], [ctx.stride] * 2, [0, 0], [1, 1], False, [0, 0], 1,
            list(ctx.needs_input_grad[:3]))
        return grad_x, grad_w, grad_b, None


def _fused_conv_relu(x: Tensor, weight: Tensor, bias: Tensor, stride: int) -> Tensor:
    return torch.ops.mkldnn._convolution_pointwise(x, weight, bias, [0, 0], [stride] * 2, [1, 1], 1, "relu",
                                                   [None], "")


# oneDNN's bf16 convolutions need AVX512 (or AVX-NE-CONVERT); an AVX2-only CPU (e.g. AMD Zen 3) runs bf16 through aten.
_ONEDNN_BF16 = torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()


def conv_relu(x: Tensor, weight: Tensor, bias: Tensor, stride: int) -> Tensor:
    """relu(conv2d(x, W, b, stride)) in x's dtype: fused by oneDNN on CPU, conv + in-place ReLU elsewhere."""
    weight, bias = weight.to(x.dtype), bias.to(x.dtype)
    fused = x.device.type == "cpu" and torch.backends.mkldnn.is_available() and (
        x.dtype != torch.bfloat16 or _ONEDNN_BF16)
    if not fused:
        # In place is safe: the convolution's backward needs its input and weight, not its output.
        return F.relu(F.conv2d(x, weight, bias, stride=stride), inplace=True)
    if torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad or bias.requires_grad):
        return _ConvReLU.apply(x, weight, bias, stride)
    return _fused_conv_relu(x, weight, bias, stride)


class Encoder(nn.Module):
    """uint8 (B, C, S, S) → features (B, repr_dim), 32·35·35 at S = 84; x/255 − 0.5 is folded into the first
    convolution."""

    def __init__(self, in_channels: int, image_size: int = 84) -> None:
        super().__init__()
        self.convs = nn.ModuleList([nn.Conv2d(in_channels, 32, 3, stride=2)] +
                                   [nn.Conv2d(32, 32, 3, stride=1) for _ in range(3)])
        side = (image_size - 3) // 2 + 1 - 6
        self.repr_dim = 32 * side * side
        self.apply(orthogonal_init)
        self.to(memory_format=torch.channels_last)

    def forward(self, obs: Tensor) -> Tensor:
        first = self.convs[0]
        # conv(W, x/255 − 0.5) + b = conv(W/255, x) + (b − 0.5·ΣW): exact since the convs have no padding.
        weight = first.weight / 255.0
        bias = first.bias - 0.5 * first.weight.sum(dim=(1, 2, 3))
        device = obs.device.type
        # The convs run in the autocast dtype themselves (conv_relu casts weights to the input's dtype), so go
        # straight from uint8 to it. The layout change is done on the uint8 bytes: measured faster than fusing
        # it into the conversion (for bf16) or converting first (a transpose of 2-4x more bytes). Augmented batches
        # come in channels_last already (shift_crop).
        dtype = torch.get_autocast_dtype(device) if torch.is_autocast_enabled(device) else torch.float32
        x = obs.contiguous(memory_format=torch.channels_last).to(dtype)
        h = conv_relu(x, weight, bias, first.stride[0])
        for conv in self.convs[1:]:
            h = conv_relu(h, conv.weight, conv.bias, conv.stride[0])
        # Flatten in NHWC order (a view under channels_last): a fixed permutation of DrQ-v2's NCHW features.
        return h.permute(0, 2, 3, 1).flatten(1)


def trunk(repr_dim: int, feature_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(repr_dim, feature_dim), nn.LayerNorm(feature_dim), nn.Tanh())


class MLP(nn.Sequential):
    """Two hidden ReLU layers; the output layer runs in fp32, also under bf16 autocast (Q, V and the policy mean are
    its outputs)."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int) -> None:
        super().__init__(nn.Linear(in_dim, hidden_dim), nn.ReLU(inplace=True),
                         nn.Linear(hidden_dim, hidden_dim), nn.ReLU(inplace=True),
                         nn.Linear(hidden_dim, out_dim))

    def forward(self, x: Tensor) -> Tensor:
        *hidden, output = self
        for layer in hidden:
            x = layer(x)
        # In bf16 (8 significant bits) Q values near 5 lie on a grid of 0.03, a third of a −0.1 step reward, and TD
        # learning reads differences of that size. The hidden layers, nearly all of a head's FLOPs, stay under
        # autocast: whole heads in fp32 made a bf16 update 1.12× slower, this 1.02×.
        with torch.autocast(x.device.type, enabled=False):
            return output(x.float())


class TruncatedNormal(torch.distributions.Normal):
    """Normal clipped to [low, high] with a straight-through gradient; noise optionally clipped (DrQ-v2)."""

    def __init__(self, loc: Tensor, scale: Tensor, low: float = -1.0, high: float = 1.0, eps: float = 1e-6) -> None:
        super().__init__(loc, scale, validate_args=False)
        self.low, self.high, self.eps = low, high, eps

    def _clamp(self, x: Tensor) -> Tensor:
        clamped = x.clamp(self.low + self.eps, self.high - self.eps)
        return x - x.detach() + clamped.detach()

    def sample(self, clip: float | None = None, sample_shape: torch.Size = torch.Size()) -> Tensor:
        noise = torch.randn(self._extended_shape(sample_shape), dtype=self.loc.dtype, device=self.loc.device)
        noise = noise * self.scale
        if clip is not None:
            noise = noise.clamp(-clip, clip)
        return self._clamp(self.loc + noise)


class Actor(nn.Module):
    """π(a | s[, c]): trunk(h), with the context c (a belief, SPEC §6) concatenated to its output when
    context_dim > 0."""

    def __init__(self, repr_dim: int, action_dim: int, feature_dim: int, hidden_dim: int, context_dim: int = 0) -> None:
        super().__init__()
        self.trunk = trunk(repr_dim, feature_dim)
        self.policy = MLP(feature_dim + context_dim, hidden_dim, action_dim)
        self.apply(orthogonal_init)

    def forward(self, h: Tensor, std: float, context: Tensor | None = None) -> TruncatedNormal:
        mu = torch.tanh(self.policy(with_context(self.trunk(h), context)))
        return TruncatedNormal(mu, torch.full_like(mu, std))


class Critic(nn.Module):
    """Twin Q(s[, c], a) on one trunk; the context joins the trunk output z before the action does."""

    def __init__(self, repr_dim: int, action_dim: int, feature_dim: int, hidden_dim: int, context_dim: int = 0) -> None:
        super().__init__()
        self.trunk = trunk(repr_dim, feature_dim)
        self.q1 = MLP(feature_dim + context_dim + action_dim, hidden_dim, 1)
        self.q2 = MLP(feature_dim + context_dim + action_dim, hidden_dim, 1)
        self.apply(orthogonal_init)

    def heads(self, z: Tensor, action: Tensor, context: Tensor | None = None) -> tuple[Tensor, Tensor]:
        za = torch.cat([with_context(z, context), action.to(z.dtype)], dim=-1)
        return self.q1(za), self.q2(za)

    def forward(self, h: Tensor, action: Tensor, context: Tensor | None = None) -> tuple[Tensor, Tensor]:
        return self.heads(self.trunk(h), action, context)


def with_context(z: Tensor, context: Tensor | None) -> Tensor:
    """[z, c] (B, F + C) in z's dtype, or z itself without a context."""
    return z if context is None else torch.cat([z, context.to(z.dtype)], dim=-1)


class OnlineLatent(nn.Module):
    """uint8 obs → critic-trunk latent z: the state the representation losses act on (SPEC §2)."""

    def __init__(self, encoder: Encoder, critic_trunk: nn.Module) -> None:
        super().__init__()
        self.encoder, self.trunk = encoder, critic_trunk

    def forward(self, obs: Tensor) -> Tensor:
        return self.trunk(self.encoder(obs))
