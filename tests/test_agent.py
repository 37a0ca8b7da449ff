import copy

import numpy as np
import pytest
import torch

import srl.agent as agent_module
from srl.agent import DrQV2Agent, linear_schedule
from srl.config import AgentConfig, DynamicsConfig, TaskConfig
from srl.losses import REGISTRY
from srl.nets import shift_crop


def tiny_agent(aux: str = "none") -> DrQV2Agent:
    torch.manual_seed(0)
    cfg = AgentConfig(feature_dim=4, hidden_dim=8, batch_size=8, num_expl_steps=0)
    task = TaskConfig(name="dmc/test", stddev_init=0.0, stddev_final=0.0, discount=0.9)
    return DrQV2Agent((9, 16, 16), 2, cfg, REGISTRY[aux][0](), task, DynamicsConfig(), torch.device("cpu"))


def tiny_batch(b: int = 8) -> dict:
    g = torch.Generator().manual_seed(1)
    return {"obs": torch.randint(0, 256, (b, 9, 16, 16), generator=g, dtype=torch.uint8),
            "next_obs": torch.randint(0, 256, (b, 9, 16, 16), generator=g, dtype=torch.uint8),
            "action": torch.rand(b, 2, generator=g) * 2 - 1,
            "reward": torch.rand(b, 1, generator=g),
            "discount": torch.full((b, 1), 0.81)}


def mean_action(actor, h):
    mu = torch.tanh(actor.policy(actor.trunk(h)))
    return mu.clamp(-1 + 1e-6, 1 - 1e-6)


def q_min(critic, h, a):
    z = critic.trunk(h)
    za = torch.cat([z, a], 1)
    return torch.minimum(critic.q1(za), critic.q2(za))


def test_critic_target_actor_loss_and_polyak(monkeypatch):
    monkeypatch.setattr(agent_module, "random_shift", lambda x: x)  # no augmentation: exact comparison
    agent = tiny_agent()
    batch = tiny_batch()
    with torch.no_grad():  # a target apart from the critic, so that bootstrapping from the wrong one shows
        for p in agent.critic_target.parameters():
            p.add_(0.1 * torch.randn_like(p))
    enc, actor, critic, target = (copy.deepcopy(m) for m in (agent.encoder, agent.actor, agent.critic,
                                                             agent.critic_target))
    with torch.no_grad():
        h, h_next = enc(batch["obs"]), enc(batch["next_obs"])
        y = batch["reward"] + batch["discount"] * q_min(target, h_next, mean_action(actor, h_next))
        za = torch.cat([critic.trunk(h), batch["action"]], 1)
        expected_critic = ((critic.q1(za) - y) ** 2).mean() + ((critic.q2(za) - y) ** 2).mean()

    metrics = agent.update(batch, step=0, log=True)
    assert metrics["critic_loss"] == pytest.approx(expected_critic.item(), rel=1e-5)
    assert metrics["critic_target_q"] == pytest.approx(y.mean().item(), rel=1e-5)

    with torch.no_grad():
        expected_actor = -q_min(agent.critic, h, mean_action(actor, h)).mean()
    assert metrics["actor_loss"] == pytest.approx(expected_actor.item(), rel=1e-5)

    for p_target, p_old, p_new in zip(agent.critic_target.parameters(), target.parameters(),
                                      agent.critic.parameters()):
        torch.testing.assert_close(p_target, 0.99 * p_old + 0.01 * p_new)


def test_aux_loss_gets_its_context_and_weight_and_the_model_its_inputs(monkeypatch):
    monkeypatch.setattr(agent_module, "random_shift", lambda x: x)
    agent = tiny_agent("dbc")  # a loss with a reward term and the dynamics model
    agent.aux_coef = 0.37
    batch = tiny_batch()
    g = torch.Generator().manual_seed(2)
    batch.update(seq_action=batch["action"][:, None], seq_reward=torch.rand(8, 1, generator=g) + 5.0,
                 seq_mask=torch.ones(8, 1),
                 seq_next_obs=torch.randint(0, 256, (8, 1, 9, 16, 16), generator=g, dtype=torch.uint8))
    enc, trunk = copy.deepcopy(agent.encoder), copy.deepcopy(agent.critic.trunk)
    with torch.no_grad():  # what the encoder before this update makes of obs_t and obs_{t+1}
        z_t, z_next = trunk(enc(batch["obs"])), trunk(enc(batch["seq_next_obs"][:, 0]))
    seen = {}

    def recording(key, fn, keep=lambda *args: args):
        def call(*args):
            seen.setdefault(key, keep(*args))  # the first call only: the critic + aux step comes first
            return fn(*args)
        return call

    monkeypatch.setattr(agent.aux, "forward", recording("ctx", agent.aux.forward, lambda ctx: ctx))
    monkeypatch.setattr(agent.dynamics, "loss", recording("dyn", agent.dynamics.loss))
    monkeypatch.setattr(agent, "_step", recording("loss", agent._step, lambda loss, *_: loss.item()))
    metrics = agent.update(batch, step=0, log=True)

    ctx = seen["ctx"]
    torch.testing.assert_close(ctx.reward, batch["seq_reward"])  # the one-step r_t, not the n-step sum
    assert ctx.gamma == 0.9 and torch.equal(ctx.action, batch["action"])
    torch.testing.assert_close(ctx.z_bar, z_t)
    assert ctx.z.requires_grad and not ctx.z_bar.requires_grad  # sg(z) is what the losses' targets read
    assert seen["loss"] == pytest.approx(metrics["critic_loss"] + 0.37 * metrics["aux_loss"], rel=1e-5)
    z_in, a_in, z_out = seen["dyn"]
    n = 2  # dynamics.batch_fraction 0.25 of 8
    torch.testing.assert_close(z_in, z_t[:n])
    torch.testing.assert_close(a_in, batch["action"][:n])
    torch.testing.assert_close(z_out, z_next[:n])  # obs_{t+1} (not the n-step next_obs), same encoder as z_t


def test_the_encoder_takes_one_adam_step_on_the_critic_loss_of_the_shifted_obs(monkeypatch):
    # A fixed shift for obs and next_obs alike, so that the reference sees the update's inputs.
    def shift(x):
        return shift_crop(x, torch.tensor([[8, 0]]).expand(x.shape[0], 2), 4)

    monkeypatch.setattr(agent_module, "random_shift", shift)
    agent = tiny_agent()  # σ = 0: the policy's draws are its mean
    batch = tiny_batch()
    enc, actor, critic, target = (copy.deepcopy(m) for m in (agent.encoder, agent.actor, agent.critic,
                                                             agent.critic_target))
    h = enc(shift(batch["obs"]))
    with torch.no_grad():  # the target is a constant: no gradient through s_{t+n}
        h_next = enc(shift(batch["next_obs"]))
        y = batch["reward"] + batch["discount"] * q_min(target, h_next, mean_action(actor, h_next))
    za = torch.cat([critic.trunk(h), batch["action"]], 1)
    loss = ((critic.q1(za) - y) ** 2).mean() + ((critic.q2(za) - y) ** 2).mean()
    grads = torch.autograd.grad(loss, list(enc.parameters()))

    agent.update(batch, step=0)
    lr, eps = agent.cfg.lr, 1e-8  # Adam's first step: lr · ĝ / (√v̂ + ε) with ĝ = g and v̂ = g²
    for g, old, new in zip(grads, enc.parameters(), agent.encoder.parameters()):
        torch.testing.assert_close(new - old, -lr * g / (g.abs() + eps), atol=1e-7, rtol=1e-3)


def test_actor_does_not_train_encoder(monkeypatch):
    agent = tiny_agent()
    encoder_params = list(agent.encoder.parameters())
    real_step, actor_steps = agent._step, []

    def spy(loss, opts, params):
        if agent.actor_opt in opts:
            # No path from the actor loss to the encoder (h is detached), and no encoder step beside the actor's.
            grads = torch.autograd.grad(loss, encoder_params, retain_graph=True, allow_unused=True)
            actor_steps.append((opts, params, grads))
        return real_step(loss, opts, params)

    monkeypatch.setattr(agent, "_step", spy)
    agent.update(tiny_batch(), step=0)
    [(opts, params, grads)] = actor_steps
    assert opts == [agent.actor_opt]
    assert not {id(p) for p in params} & {id(p) for p in encoder_params}
    assert all(g is None for g in grads)


def test_non_finite_update_is_skipped_and_counted():
    agent = tiny_agent()
    before = copy.deepcopy(agent.critic.state_dict())
    batch = tiny_batch()
    batch["reward"][0, 0] = float("nan")
    agent.update(batch, step=0)
    assert agent.skipped_updates == 1
    for k, v in agent.critic.state_dict().items():
        assert torch.equal(v, before[k])


def test_stddev_schedule():
    assert linear_schedule(1.0, 0.1, 500_000, 0) == 1.0
    assert linear_schedule(1.0, 0.1, 500_000, 250_000) == pytest.approx(0.55)
    assert linear_schedule(1.0, 0.1, 500_000, 500_000) == pytest.approx(0.1)
    assert linear_schedule(1.0, 0.1, 500_000, 10**7) == pytest.approx(0.1)
    agent = tiny_agent()
    agent.task.stddev_init, agent.task.stddev_final, agent.task.stddev_duration = 1.0, 0.2, 100
    assert agent.stddev(50) == pytest.approx(0.6)


def test_exploration_is_uniform_then_policy():
    agent = tiny_agent()
    agent.cfg.num_expl_steps = 10
    obs = torch.randint(0, 256, (9, 16, 16), dtype=torch.uint8).numpy()
    random_actions = [agent.act(obs, step=0, eval_mode=False) for _ in range(200)]
    assert min(a.min() for a in random_actions) < -0.9 and max(a.max() for a in random_actions) > 0.9
    eval_a, eval_b = agent.act(obs, step=0, eval_mode=True), agent.act(obs, step=0, eval_mode=True)
    assert (eval_a == eval_b).all() and eval_a.dtype.name == "float32"


def test_sampled_evaluation_draws_from_the_policy_at_the_steps_sigma():
    agent = tiny_agent()
    agent.cfg.num_expl_steps = 10  # eval_policy=sample never acts uniformly, even at step 0
    agent.task.stddev_init = agent.task.stddev_final = 0.2
    obs = torch.randint(0, 256, (9, 16, 16), dtype=torch.uint8).numpy()
    mean = agent.act(obs, step=0, eval_mode=True)
    draws = np.stack([agent.act(obs, step=0, eval_mode=True, sample=True) for _ in range(400)])
    assert (np.abs(draws - mean) > 1e-4).any(1).all()  # every draw is off the mean
    # Noise N(0, 0.2²) on the mean, clipped to [-1, 1]: the spread is σ where the mean is away from the bounds.
    inner = np.abs(mean) < 0.4
    assert inner.any()
    np.testing.assert_allclose(draws.std(0)[inner], 0.2, rtol=0.15)
    np.testing.assert_allclose(draws.mean(0)[inner], mean[inner], atol=0.05)


@pytest.mark.parametrize("aux", ["none", "srl"])
def test_state_dict_round_trip(aux):
    a = tiny_agent(aux)
    torch.manual_seed(1)  # b starts from other weights, so that a network left out of the state shows
    b = DrQV2Agent((9, 16, 16), 2, a.cfg, REGISTRY[aux][0](), a.task, DynamicsConfig(), torch.device("cpu"))
    batch = tiny_batch()
    if aux == "srl":
        g = torch.Generator().manual_seed(2)
        batch.update(seq_action=torch.rand(8, 2, 2, generator=g) * 2 - 1, seq_reward=torch.rand(8, 2, generator=g),
                     seq_mask=torch.ones(8, 2),
                     seq_next_obs=torch.randint(0, 256, (8, 1, 9, 16, 16), generator=g, dtype=torch.uint8))
    a.update(batch, step=0)
    b.load_state_dict(a.state_dict())
    # Every network and optimizer the agent holds, found by attribute (not through the lists state_dict reads).
    nets = {k: v for k, v in vars(a).items() if isinstance(v, torch.nn.Module) and k != "online"}
    opts = {k: v for k, v in vars(a).items() if isinstance(v, torch.optim.Optimizer)}
    assert {"encoder", "actor", "critic", "critic_target"} <= nets.keys() and len(opts) >= 3
    for name, net in nets.items():
        other = getattr(b, name).state_dict()
        assert all(torch.equal(v, other[k]) for k, v in net.state_dict().items()), name
    for name, opt in opts.items():
        state, other = opt.state_dict()["state"], getattr(b, name).state_dict()["state"]
        assert state.keys() == other.keys() and state, name
        assert all(torch.equal(v, other[i][k]) for i in state for k, v in state[i].items()), name


def fixed_normal(magnitude: float):
    """A torch.randn stand-in: ε = +m, −m, +m, … in flat order, so that a draw's noise is known exactly."""
    def randn(*size, dtype=None, device=None, **_):
        shape = torch.Size(size[0] if len(size) == 1 and not isinstance(size[0], int) else size)
        signs = torch.where(torch.arange(shape.numel()) % 2 == 0, 1.0, -1.0)
        return (magnitude * signs).reshape(shape).to(dtype or torch.float32)
    return randn


def test_target_and_actor_actions_carry_noise_clipped_at_stddev_clip(monkeypatch):
    monkeypatch.setattr(agent_module, "random_shift", lambda x: x)
    agent = tiny_agent()
    agent.task.stddev_init = agent.task.stddev_final = 1.0  # σ = 1, ε = ±2: σ·ε = ±2 is clipped to ±0.3
    batch = tiny_batch()
    enc, actor = copy.deepcopy(agent.encoder), copy.deepcopy(agent.actor)
    seen = {"critic": [], "target": []}
    agent.critic.q1.register_forward_pre_hook(lambda _m, args: seen["critic"].append(args[0][:, -2:].clone()))
    agent.critic_target.q1.register_forward_pre_hook(lambda _m, args: seen["target"].append(args[0][:, -2:].clone()))
    with torch.no_grad():
        h, h_next = enc(batch["obs"]), enc(batch["next_obs"])
        mean, mean_next = mean_action(actor, h), mean_action(actor, h_next)
    signs = torch.tensor([[1.0, -1.0]])
    monkeypatch.setattr(torch, "randn", fixed_normal(2.0))
    agent.update(batch, step=0)

    # a' ~ π(s') and ã ~ π(s) (DrQ-v2): clamp(mean + clamp(σ·ε, −0.3, 0.3), −1, 1), the bounds less 1e-6.
    (a_next,), (_buffer_action, a_tilde) = seen["target"], seen["critic"]
    want_next = (mean_next + 0.3 * signs).clamp(-1 + 1e-6, 1 - 1e-6)
    want_tilde = (mean + 0.3 * signs).clamp(-1 + 1e-6, 1 - 1e-6)
    torch.testing.assert_close(a_next, want_next)
    torch.testing.assert_close(a_tilde, want_tilde)
    # The check has power: these differ from the mean (σ = 0) and from the unclipped draw clamp(mean ± 2).
    for want, mu in ((want_next, mean_next), (want_tilde, mean)):
        assert (want - mu).abs().max() > 0.1
        assert (want - (mu + 2.0 * signs).clamp(-1 + 1e-6, 1 - 1e-6)).abs().max() > 0.1


def test_acting_noise_is_not_clipped(monkeypatch):
    # DrQ-v2 acts with dist.sample(clip=None): only the [-1, 1] range bounds an exploration draw, not stddev_clip.
    agent = tiny_agent()
    agent.task.stddev_init = agent.task.stddev_final = 1.0
    with torch.no_grad():  # a policy mean of exactly 0
        agent.actor.policy[4].weight.zero_()
        agent.actor.policy[4].bias.zero_()
    obs = torch.randint(0, 256, (9, 16, 16), dtype=torch.uint8).numpy()
    torch.manual_seed(0)
    draws = np.stack([agent.act(obs, step=0, eval_mode=False) for _ in range(300)])
    assert (np.abs(draws) > 0.3).mean() > 0.6  # P(|N(0, 1)| > 0.3) = 0.76; clipped at 0.3 it would be 0
    np.testing.assert_allclose(draws.std(0), 0.72, atol=0.06)  # clamp(N(0, 1), −1, 1) has std 0.718
    with monkeypatch.context() as m:
        m.setattr(torch, "randn", fixed_normal(0.8))
        np.testing.assert_allclose(agent.act(obs, step=0, eval_mode=False), [0.8, -0.8], rtol=1e-6)


def test_next_obs_is_augmented_before_the_target_encodes_it(monkeypatch):
    # A fixed shift stands in for the random one: the target must bootstrap from the shifted s', not the raw one.
    def shift(x):
        return shift_crop(x, torch.tensor([[8, 0]]).expand(x.shape[0], 2), pad=4)

    monkeypatch.setattr(agent_module, "random_shift", shift)
    agent = tiny_agent()
    batch = tiny_batch()
    enc, actor, target = (copy.deepcopy(m) for m in (agent.encoder, agent.actor, agent.critic_target))
    with torch.no_grad():
        h_next = enc(shift(batch["next_obs"]))
        y = batch["reward"] + batch["discount"] * q_min(target, h_next, mean_action(actor, h_next))  # σ = 0
        raw = batch["reward"] + batch["discount"] * q_min(target, enc(batch["next_obs"]),
                                                          mean_action(actor, enc(batch["next_obs"])))
    metrics = agent.update(batch, step=0, log=True)
    assert metrics["critic_target_q"] == pytest.approx(y.mean().item(), rel=1e-5)
    assert abs(y.mean().item() - raw.mean().item()) > 1e-3  # the check can tell the two apart


def test_uniform_exploration_ends_at_num_expl_steps():
    agent = tiny_agent()  # σ = 0: a policy draw is the policy mean
    agent.cfg.num_expl_steps = 10
    obs = torch.randint(0, 256, (9, 16, 16), dtype=torch.uint8).numpy()
    mean = agent.act(obs, step=0, eval_mode=True)
    np.random.seed(0)
    want = np.random.uniform(-1.0, 1.0, 2).astype(np.float32)
    np.random.seed(0)
    np.testing.assert_array_equal(agent.act(obs, step=9, eval_mode=False), want)  # the last uniform step
    assert np.abs(want - mean).max() > 1e-3
    for step in (10, 11, 10**6):  # from step num_expl_steps on, the policy acts
        np.testing.assert_allclose(agent.act(obs, step=step, eval_mode=False), mean, atol=1e-6)
