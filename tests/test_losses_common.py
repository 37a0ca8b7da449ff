"""W2 closed form, latent diagnostics, config validation, the registry and the Hydra `aux` group."""
import math
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from torch import nn

from srl.losses import REGISTRY, AuxConfig, AuxContext, AuxLoss, latent_diagnostics, make_aux
from srl.config import register_configs
from srl.losses.dbc import DBCConfig
from srl.losses.distances import gaussian_w2
from srl.losses.srl import SRLConfig

CFG_DIR = Path(__file__).resolve().parents[1] / "cfgs"


@pytest.mark.parametrize("m1,s1,m2,s2", [(0.0, 1.0, 0.0, 1.0), (0.3, 0.5, -1.2, 2.0), (2.0, 0.1, 2.5, 0.1)])
def test_w2_matches_quantile_integral(m1, s1, m2, s2):
    # W2² of 1-d laws = ∫₀¹ (F⁻¹(u) − G⁻¹(u))² du, midpoint rule on a fine grid.
    u = (torch.arange(400_000, dtype=torch.float64) + 0.5) / 400_000
    f = torch.distributions.Normal(torch.tensor(m1, dtype=torch.float64), s1).icdf(u)
    g = torch.distributions.Normal(torch.tensor(m2, dtype=torch.float64), s2).icdf(u)
    numeric = (f - g).pow(2).mean().sqrt().item()
    closed = gaussian_w2(*(torch.tensor([[v]], dtype=torch.float64) for v in (m1, s1, m2, s2)), per_dim=True)
    assert closed.item() == pytest.approx(numeric, abs=2e-3)


def test_w2_of_the_vector_combines_the_coordinates():
    mu_i, s_i, mu_j, s_j = torch.randn(5, 4), torch.rand(5, 4), torch.randn(5, 4), torch.rand(5, 4)
    per_dim = gaussian_w2(mu_i, s_i, mu_j, s_j, per_dim=True)
    torch.testing.assert_close(gaussian_w2(mu_i, s_i, mu_j, s_j), per_dim.pow(2).sum(-1).sqrt())


def test_effective_rank_of_rank_one_and_orthonormal_matrices():
    torch.manual_seed(0)
    rank_one = torch.randn(32, 1) @ torch.randn(1, 8)
    assert latent_diagnostics(rank_one)["effective_rank"] == pytest.approx(1.0, abs=1e-3)
    orthonormal, _ = torch.linalg.qr(torch.randn(32, 8))
    assert latent_diagnostics(orthonormal)["effective_rank"] == pytest.approx(8.0, abs=1e-4)


def test_effective_rank_uses_l1_normalised_singular_values():
    z = torch.tensor([[3.0, 0.0], [0.0, 1.0], [0.0, 0.0]])  # singular values 3 and 1
    p = [0.75, 0.25]
    expected = math.exp(-sum(q * math.log(q) for q in p))
    assert latent_diagnostics(z)["effective_rank"] == pytest.approx(expected, rel=1e-5)


def test_pairwise_distance_statistics_match_brute_force():
    torch.manual_seed(0)
    z = torch.randn(7, 4, requires_grad=True)
    stats = latent_diagnostics(z)
    rows = z.tolist()
    dists = [math.dist(rows[i], rows[j]) for i in range(7) for j in range(i + 1, 7)]
    mean = sum(dists) / len(dists)
    std = math.sqrt(sum((d - mean) ** 2 for d in dists) / len(dists))
    assert stats["latent_dist_mean"] == pytest.approx(mean, rel=1e-5)
    assert stats["latent_dist_std"] == pytest.approx(std, rel=1e-5)
    assert all(isinstance(v, float) for v in stats.values())


@pytest.mark.parametrize("cls,kwargs,key", [
    (SRLConfig, {"horizon": -1}, "aux.horizon"),
    (SRLConfig, {"mu_c": 0.0}, "aux.mu_c"),
    (SRLConfig, {"mu_c": -0.5}, "aux.mu_c"),
    (SRLConfig, {"mu_c": 0.5, "c1": 0.3}, "aux.c1"),
    (SRLConfig, {"c1": 0.0}, "aux.c1"),
    (SRLConfig, {"target": "frozen"}, "aux.target"),
    (SRLConfig, {"rollout": "dreamed"}, "aux.rollout"),
    (SRLConfig, {"ema_tau": 0.0}, "aux.ema_tau"),
    (SRLConfig, {"coef": -1.0}, "aux.coef"),
    (DBCConfig, {"distance": "l1"}, "aux.distance"),
    (DBCConfig, {"reward_coef": -1.0}, "aux.reward_coef"),
])
def test_config_validation(cls, kwargs, key):
    with pytest.raises(ValueError, match=key):
        cls(**kwargs)


def test_make_aux_rejects_unknown_names_and_validates_dicts():
    with pytest.raises(ValueError, match="unknown aux loss 'srll'"):
        make_aux({"name": "srll"}, 50, 6, nn.Identity())
    with pytest.raises(ValueError, match="aux.horizon"):
        make_aux({"name": "srl", "horizon": -2}, 50, 6, nn.Identity())


def test_none_adds_nothing():
    loss = make_aux(AuxConfig(), 50, 6, nn.Linear(3, 50))
    assert list(loss.parameters()) == [] and (loss.seq_len, loss.seq_obs, loss.uses_dynamics) == (0, 0, False)
    z = torch.randn(4, 50, requires_grad=True)
    ctx = AuxContext(z=z, z_bar=z.detach(), obs=torch.zeros(4, 9, 8, 8, dtype=torch.uint8), action=torch.zeros(4, 6),
                     reward=torch.zeros(4, 1), seq_action=None, seq_reward=None, seq_mask=None, seq_next_obs=None,
                     encode=lambda o: o, dynamics=None, gamma=0.99)
    value, metrics = loss(ctx)
    assert value.item() == 0.0 and metrics == {}


@pytest.fixture(scope="module")
def hydra_aux():
    register_configs()
    with initialize_config_dir(config_dir=str(CFG_DIR), version_base="1.3"):
        yield lambda *overrides: compose(config_name=None, overrides=list(overrides)).aux


def test_every_registered_loss_has_a_yaml_that_builds_it(hydra_aux):
    assert {p.stem for p in (CFG_DIR / "aux").glob("*.yaml")} == set(REGISTRY)
    for name, (config_cls, loss_cls) in REGISTRY.items():
        cfg = hydra_aux(f"+aux={name}")
        assert cfg.name == name
        loss = make_aux(cfg, 50, 6, nn.Linear(3, 50))
        assert type(loss) is loss_cls and type(loss.cfg) is config_cls


def test_srl_preset_and_typos(hydra_aux):
    cfg = hydra_aux("+aux=srl")
    assert (cfg.mu_c, cfg.c1, cfg.horizon, cfg.coef, cfg.target, cfg.rollout) == (0.5, 0.1, 2, 1.0, "detach", "model")
    assert hydra_aux("+aux=dbc").coef == 0.5
    with pytest.raises(ConfigCompositionException):
        hydra_aux("+aux=srl", "aux.mu_cc=1.0")
    with pytest.raises(ConfigCompositionException):
        hydra_aux("+aux=srl", "aux.horizon=two")
    with pytest.raises(ValueError, match="aux.mu_c"):
        make_aux(hydra_aux("+aux=srl", "aux.mu_c=0"), 50, 6, nn.Identity())


def test_a_loss_without_forward_is_refused_when_built():
    class NoForward(AuxLoss):
        pass

    with pytest.raises(TypeError, match="forward"):
        NoForward(AuxConfig(), 50, 6, nn.Identity())


class NextLatentCosine(AuxLoss):
    """Reads obs_{t+1}, so it must declare seq_obs = 1; the tests below leave that out or break the return."""

    def forward(self, ctx):
        target = ctx.encode(ctx.seq_next_obs[:, 0])
        loss = (1 - torch.cosine_similarity(ctx.z, target, dim=-1)).mean()
        return loss, {"loss": loss.item()}


class Undeclared(NextLatentCosine):
    pass


class Declared(NextLatentCosine):
    seq_obs = 1


class NotScalar(Declared):
    def forward(self, ctx):
        return super().forward(ctx)[0].expand(3), {}


@pytest.mark.parametrize("loss_cls, message", [
    (Undeclared, r"aux loss Undeclared fails on a toy batch of what it declares \(seq_len 0, seq_obs 0, "
                 r"uses_dynamics False\): TypeError: 'NoneType' object is not subscriptable"),
    (NotScalar, r"aux loss NotScalar: forward\(\) must return \(a scalar loss tensor, metrics\)")])
def test_a_loss_breaking_its_contract_is_named_when_the_agent_is_built(monkeypatch, loss_cls, message):
    from srl.agent import DrQV2Agent
    from srl.config import AgentConfig, DynamicsConfig, TaskConfig

    def build(cls):
        monkeypatch.setitem(REGISTRY, "none", (AuxConfig, cls))
        return DrQV2Agent((9, 16, 16), 2, AgentConfig(feature_dim=4, hidden_dim=8), AuxConfig(),
                          TaskConfig(name="dmc/test"), DynamicsConfig(), torch.device("cpu"))

    assert type(build(Declared).aux) is Declared
    with pytest.raises(ValueError, match=message):
        build(loss_cls)
