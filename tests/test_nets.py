import pytest
import torch
import torch.nn.functional as F

from srl.nets import Encoder, TruncatedNormal, random_shift, shift_crop


def grid_sample_shift(x: torch.Tensor, shift: torch.Tensor, pad: int) -> torch.Tensor:
    """DrQ-v2's formulation: replicate pad, then bilinear grid_sample on a base grid moved by the shift."""
    n, _, h, w = x.shape
    x = F.pad(x, (pad, pad, pad, pad), mode="replicate")
    eps = 1.0 / (h + 2 * pad)
    line = torch.linspace(-1.0 + eps, 1.0 - eps, h + 2 * pad, dtype=torch.float64)[:h]
    base = torch.stack([line.unsqueeze(0).expand(h, h), line.unsqueeze(1).expand(h, h)], dim=2)  # (h, w, [x, y])
    grid = base.unsqueeze(0) + shift.to(torch.float64).view(n, 1, 1, 2) * (2.0 / (h + 2 * pad))
    return F.grid_sample(x, grid, padding_mode="zeros", align_corners=False)


def test_integer_crop_equals_grid_sample():
    g = torch.Generator().manual_seed(0)
    obs = torch.randint(0, 256, (16, 9, 84, 84), generator=g, dtype=torch.uint8)
    shift = torch.randint(0, 9, (16, 2), generator=g)
    shift[0] = torch.tensor([0, 0])
    shift[1] = torch.tensor([8, 8])
    shift[2] = torch.tensor([8, 0])
    ours = shift_crop(obs, shift, pad=4)
    reference = grid_sample_shift(obs.to(torch.float64), shift, pad=4)
    assert ours.dtype == torch.uint8 and ours.is_contiguous(memory_format=torch.channels_last)  # the encoder's layout
    assert torch.equal(ours.to(torch.float64), reference.round())
    assert (ours.to(torch.float64) - reference).abs().max() < 1e-6


def test_shift_moves_content_by_offset():
    obs = torch.arange(84 * 84, dtype=torch.int64).reshape(1, 1, 84, 84).to(torch.uint8)
    out = shift_crop(obs, torch.tensor([[6, 2]]), pad=4)  # dx = +2, dy = -2
    assert torch.equal(out[0, 0, 10, 10], obs[0, 0, 8, 12])
    assert torch.equal(out[0, 0, 0, 0], obs[0, 0, 0, 2])  # replicate padding at the top edge


def test_random_shift_is_per_sample_and_bounded():
    torch.manual_seed(0)
    obs = torch.randint(0, 256, (2000, 3, 20, 20), dtype=torch.uint8)
    out = random_shift(obs, pad=4)
    assert out.shape == obs.shape and out.dtype == torch.uint8
    # Recover each sample's offset: the one of the 81 integer crops of the padded image that it equals.
    padded = F.pad(obs.float(), (4, 4, 4, 4), mode="replicate")
    found = torch.full((2000,), -1)
    for dy in range(9):
        for dx in range(9):
            match = (padded[:, :, dy:dy + 20, dx:dx + 20] == out.float()).flatten(1).all(1)
            found[match & (found < 0)] = dy * 9 + dx
    assert (found >= 0).all()  # every output is a crop at an offset in [0, 8]²
    counts = torch.bincount(found, minlength=81)
    assert counts.min() > 5 and counts.max() < 50  # each of the 81 offsets drawn, about 25 times each


def test_encoder_folds_normalisation_into_first_conv():
    torch.manual_seed(0)
    enc = Encoder(9)
    obs = torch.randint(0, 256, (4, 9, 84, 84), dtype=torch.uint8)
    h = obs.float() / 255.0 - 0.5
    for conv in enc.convs:
        h = F.relu(F.conv2d(h, conv.weight, conv.bias, stride=conv.stride))
    expected = h.permute(0, 2, 3, 1).flatten(1)
    assert enc.repr_dim == 32 * 35 * 35
    torch.testing.assert_close(enc(obs), expected, rtol=1e-4, atol=1e-5)


def test_truncated_normal_clips_noise_and_range():
    torch.manual_seed(0)
    loc = torch.full((10000, 1), 0.95)
    dist = TruncatedNormal(loc, torch.full_like(loc, 1.0))
    sample = dist.sample(clip=0.3)
    assert sample.max() <= 1.0 - 1e-6 + 1e-7
    assert sample.min() >= 0.95 - 0.3 - 1e-6
    free = dist.sample()
    assert free.min() >= -1.0 + 1e-6 - 1e-7 and free.max() <= 1.0 - 1e-6 + 1e-7
    loc.requires_grad_(True)
    TruncatedNormal(loc, torch.full_like(loc, 1.0)).sample(clip=0.3).sum().backward()
    assert torch.all(loc.grad == 1.0)  # straight-through gradient through the clamp


def test_noise_is_scaled_by_sigma_before_it_is_clipped(monkeypatch):
    # DrQ-v2: noise = clamp(σ·ε, −c, c), so |noise| reaches c; clipping ε first would cap it at c·σ (0.15 here).
    eps = torch.tensor([[-3.0, -0.4, 0.2, 0.4, 3.0]])
    monkeypatch.setattr(torch, "randn", lambda *args, **kwargs: eps.clone())
    loc = torch.full((1, 5), 0.1)
    dist = TruncatedNormal(loc, torch.full_like(loc, 0.5))
    # σ·ε = [-1.5, -0.2, 0.1, 0.2, 1.5]: clipped at ±0.3, then added to the mean 0.1.
    torch.testing.assert_close(dist.sample(clip=0.3), torch.tensor([[-0.2, -0.1, 0.2, 0.3, 0.4]]))
    # Unclipped noise: only the action range [-1, 1] (less eps) bounds it.
    torch.testing.assert_close(dist.sample(), torch.tensor([[-1.0 + 1e-6, -0.1, 0.2, 0.3, 1.0 - 1e-6]]))


def test_clipped_noise_reaches_the_clip_not_clip_times_sigma():
    torch.manual_seed(0)
    loc = torch.zeros(10000, 1)
    sample = TruncatedNormal(loc, torch.full_like(loc, 0.5)).sample(clip=0.3)
    assert sample.abs().max() == pytest.approx(0.3)  # P(|N(0, 0.5²)| > 0.3) = 0.55: most draws sit at the clip
    assert (sample.abs() > 0.2999).float().mean() == pytest.approx(0.55, abs=0.03)


def test_orthogonal_init_with_relu_gain_for_convs_and_zero_biases():
    from srl.nets import Actor, Critic

    nets = [Encoder(9, 84), Actor(39200, 6, 50, 1024), Critic(39200, 6, 50, 1024)]
    layers = [m for net in nets for m in net.modules() if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear))]
    assert len(layers) == 4 + 4 + 7
    for layer in layers:
        w = layer.weight.detach().flatten(1).double()  # (out, in·k·k): orthonormal rows, or columns when out > in
        gram = w @ w.T if w.shape[0] <= w.shape[1] else w.T @ w
        gain2 = 2.0 if isinstance(layer, torch.nn.Conv2d) else 1.0  # calculate_gain("relu")² = 2
        torch.testing.assert_close(gram, gain2 * torch.eye(len(gram), dtype=torch.float64), atol=1e-5, rtol=0)
        assert not layer.bias.any()


def test_trunk_is_the_linear_then_layer_norm_then_tanh():
    from srl.nets import trunk

    net = trunk(12, 5)
    with torch.no_grad():
        net[1].weight.uniform_(0.5, 2.0), net[1].bias.uniform_(-1.0, 1.0)  # LayerNorm's affine part takes part
    h = torch.randn(7, 12) * 3
    y = h @ net[0].weight.T + net[0].bias
    y = (y - y.mean(1, keepdim=True)) / (y.var(1, unbiased=False, keepdim=True) + 1e-5).sqrt()
    torch.testing.assert_close(net(h), torch.tanh(y * net[1].weight + net[1].bias))
