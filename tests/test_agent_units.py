"""Hand-computed checks of the DreamerV3 building blocks and the Agent API."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from microdreamer.agent import PRESETS, Agent, AgentConfig
from microdreamer.agent.behavior import Actor, PercentileNorm, lambda_return
from microdreamer.agent.convs import StridedConv2d, StridedConvTranspose2d, _StridedConv
from microdreamer.agent.nets import (
    ConvDecoder,
    ConvEncoder,
    categorical_kl,
    free_bits,
    sample_onehot,
    symexp,
    symlog,
    twohot_bins,
    twohot_encode,
    twohot_loss,
    twohot_mean,
    unimix_logits,
    unimix_probs,
)
from microdreamer.agent.optim import LaProp
from microdreamer.agent.runtime import cpu_bf16_supported, keep_freed_memory

torch.set_num_threads(2)


def test_symlog_symexp_values():
    x = torch.tensor([0.0, math.e - 1, -(math.e - 1), math.e**2 - 1])
    assert torch.allclose(symlog(x), torch.tensor([0.0, 1.0, -1.0, 2.0]))
    y = torch.tensor([-1000.0, -3.5, 0.0, 0.2, 42.0])
    assert torch.allclose(symexp(symlog(y)), y, rtol=1e-5)
    assert torch.allclose(symexp(torch.tensor([1.0])), torch.tensor([math.e - 1]))


def test_twohot_encode_and_expectation():
    bins = torch.tensor([-2.0, -1.0, 0.0, 1.0, 2.0])
    enc = twohot_encode(torch.tensor([0.25, -1.0, 5.0, -7.0, 1.5]), bins)
    expected = torch.tensor([
        [0, 0, 0.75, 0.25, 0],
        [0, 1.0, 0, 0, 0],
        [0, 0, 0, 0, 1.0],  # clipped to the edge bin
        [1.0, 0, 0, 0, 0],
        [0, 0, 0, 0.5, 0.5],
    ])
    assert torch.allclose(enc, expected)
    # the expectation of a two-hot distribution recovers the value (in symexp units)
    logits = torch.log(enc[:1] + 1e-12)
    assert torch.allclose(twohot_mean(logits, bins), symexp(torch.tensor([0.25])), atol=1e-5)


def test_twohot_head_zero_init_predicts_zero_and_loss():
    bins = twohot_bins(255)
    assert bins[127] == 0 and len(bins) == 255
    logits = torch.zeros(3, 255)
    assert torch.allclose(twohot_mean(logits, bins), torch.zeros(3), atol=1e-6)
    # uniform logits: cross-entropy is log(255) whatever the target
    loss = twohot_loss(logits, torch.tensor([0.0, 3.0, -100.0]), bins)
    assert torch.allclose(loss, torch.full((3,), math.log(255)), atol=1e-5)
    # a target that sits on a bin is recovered exactly by that bin's one-hot logits
    target = symexp(bins[200:201])
    sharp = torch.full((1, 255), -1e4)
    sharp[0, 200] = 0.0
    assert torch.allclose(twohot_mean(sharp, bins), target, rtol=1e-4)
    # the regularised loss is the sum of the two cross-entropies
    logits = torch.randn(4, 255)
    a, b = torch.randn(4) * 5, torch.randn(4) * 50
    both = twohot_loss(logits, a, bins, b, 0.3)
    ref = twohot_loss(logits, a, bins) + 0.3 * twohot_loss(logits, b, bins)
    assert torch.allclose(both, ref, atol=1e-5)


def test_unimix():
    logits = torch.log(torch.tensor([[1.0, 1e-30, 1e-30, 1e-30]]))
    probs = unimix_logits(logits, 0.01).exp()
    assert torch.allclose(probs, torch.tensor([[0.9925, 0.0025, 0.0025, 0.0025]]), atol=1e-6)
    assert torch.allclose(unimix_logits(logits, 0.0).exp(), logits.softmax(-1))
    assert torch.allclose(unimix_probs(logits, 0.01), probs)


def test_untrained_actor_is_near_uniform():
    # the reference's policy outscale 0.01: every action about equally likely at the start,
    # and a continuous actor centred with its widest spread
    torch.manual_seed(0)
    feat = torch.randn(512, 64)
    logp, _ = Actor(64, 9, True, AgentConfig(units=32)).dist(feat)
    entropy = -(logp.exp() * logp).sum(-1)
    assert entropy.min() > 0.995 * math.log(9)
    mean, std = Actor(64, 2, False, AgentConfig(units=32)).dist(feat)
    assert mean.abs().mean() < 0.1 and std.min() > 0.85


def test_sample_onehot_frequencies_and_straight_through():
    torch.manual_seed(0)
    probs = torch.tensor([0.5, 0.0025, 0.2, 0.2975, 0.0])
    sample = sample_onehot(probs.expand(200_000, 2, 5))
    assert torch.equal(sample.sum(-1), torch.ones(200_000, 2))
    assert set(sample.unique().tolist()) == {0.0, 1.0}
    freq = sample.mean(0)
    # binomial standard error is at most 0.0012 here; the zero-probability class never hit
    assert torch.allclose(freq, probs.expand(2, 5), atol=0.006), freq
    assert float(freq[:, 4].max()) == 0.0
    # straight-through: forward value is the one-hot, gradient is that of the probabilities
    logits = torch.randn(3, 4, 6, requires_grad=True)
    lp = torch.log_softmax(logits, -1)
    st = sample_onehot(lp.exp())
    assert torch.allclose(st.detach().sum(-1), torch.ones(3, 4))
    weights = torch.randn(3, 4, 6)
    grad = torch.autograd.grad((st * weights).sum(), logits, retain_graph=True)[0]
    ref = torch.autograd.grad((lp.exp() * weights).sum(), logits)[0]
    assert torch.allclose(grad, ref, atol=1e-6)
    with torch.no_grad():
        assert sample_onehot(lp.exp()).grad_fn is None


def test_kl_value_free_bits_and_balancing():
    p = torch.tensor([[[0.5, 0.5]]])
    q = torch.tensor([[[0.25, 0.75]]])
    kl = categorical_kl(p.log(), q.log())
    assert torch.allclose(kl, torch.tensor([0.5 * math.log(2) + 0.5 * math.log(2 / 3)]))
    # free bits: below 1 nat the loss is flat (no gradient), above it is the KL
    x = torch.tensor([0.5, 2.0], requires_grad=True)
    y = free_bits(x, 1.0)
    assert torch.allclose(y, torch.tensor([1.0, 2.0]))
    y.sum().backward()
    assert x.grad.tolist() == [0.0, 1.0]
    # balancing: dyn trains the prior only, rep the posterior only
    post = torch.randn(2, 3, 4, requires_grad=True)
    prior = torch.randn(2, 3, 4, requires_grad=True)
    lp, lq = post.log_softmax(-1), prior.log_softmax(-1)
    dyn = categorical_kl(lp.detach(), lq).sum()
    grads = torch.autograd.grad(dyn, [post, prior], allow_unused=True)
    assert grads[0] is None and grads[1].abs().sum() > 0
    rep = categorical_kl(lp, lq.detach()).sum()
    grads = torch.autograd.grad(rep, [post, prior], allow_unused=True)
    assert grads[0].abs().sum() > 0 and grads[1] is None
    cfg = AgentConfig.from_preset("tiny")
    assert cfg.loss_scales["dyn"] == 1.0 and cfg.loss_scales["rep"] == 0.1
    assert AgentConfig.from_preset("tiny", v1=True).loss_scales["dyn"] == 0.5


def test_percentile_normaliser():
    norm = PercentileNorm(decay=0.99, limit=1.0)
    norm.update(torch.arange(101.0))  # 5th pct = 5, 95th = 95
    lo, scale = norm.stats()
    assert lo.item() == pytest.approx(5.0) and scale.item() == pytest.approx(90.0)
    norm.update(torch.zeros(50))
    # debiased EMA: (0.99 * 0.01 * p + 0.01 * 0) / (1 - 0.99 ** 2)
    corr = 1 - 0.99**2
    lo, scale = norm.stats()
    assert lo.item() == pytest.approx(0.99 * 0.01 * 5 / corr, rel=1e-5)
    assert scale.item() == pytest.approx(0.99 * 0.01 * 90 / corr, rel=1e-5)
    small = PercentileNorm()
    small.update(torch.full((10,), 0.3))
    assert small.stats()[1].item() == 1.0  # floor


def test_lambda_return_matches_recursion():
    g = torch.Generator().manual_seed(0)
    n, t, lam = 3, 7, 0.95
    rew = torch.randn(n, t + 1, generator=g)
    live = 0.99 * (torch.rand(n, t + 1, generator=g) > 0.2).float()
    val = torch.randn(n, t + 1, generator=g)
    last = torch.rand(n, t + 1, generator=g) > 0.8
    for use_last in (False, True):
        ret = lambda_return(rew, live, val, lam, last if use_last else None).numpy()
        r, c, v, m = rew.numpy(), live.numpy(), val.numpy(), last.numpy()
        ref = np.zeros((n, t))
        for i in range(n):
            nxt = v[i, t]
            for k in reversed(range(t)):
                lk = lam * (1 - m[i, k + 1]) if use_last else lam
                ref[i, k] = r[i, k + 1] + c[i, k + 1] * ((1 - lk) * v[i, k + 1] + lk * nxt)
                nxt = ref[i, k]
        np.testing.assert_allclose(ret, ref, rtol=1e-5, atol=1e-5)
    # lam = 0: one-step TD targets
    one = lambda_return(rew, live, val, 0.0)
    assert torch.allclose(one, rew[:, 1:] + live[:, 1:] * val[:, 1:])


def test_laprop_corrects_a_tensor_that_starts_later_from_its_own_first_step():
    early, late = torch.nn.Parameter(torch.ones(3)), torch.nn.Parameter(torch.ones(3))
    opt = LaProp([early, late], lr=0.1, agc=0.0, warmup=0)
    for step in range(4):
        early.grad = torch.full((3,), 0.5)
        late.grad = torch.full((3,), 2.0) if step == 3 else None  # held back three steps
        before = late.detach().clone()
        opt.step()
    # LaProp's first bias-corrected step is the rate times the gradient's sign; with the
    # early tensor's count (4) it would be about 0.37 of it
    assert torch.allclose(before - late.detach(), torch.full((3,), 0.1))
    assert float(opt.state[late]["step"]) == 1 and float(opt.state[early]["step"]) == 4


def test_laprop_first_step_and_agc():
    p = torch.nn.Parameter(torch.tensor([1.0, -2.0, 3.0]))
    opt = LaProp([p], lr=0.1, eps=1e-20, agc=0.0, warmup=0)
    p.grad = torch.tensor([0.5, -4.0, 0.0])
    opt.step()
    # first step: nu_hat = g^2, so the update is lr * sign(g)
    assert torch.allclose(p.detach(), torch.tensor([0.9, -1.9, 3.0]))
    # adaptive clipping scales each tensor's gradient to at most agc * max(pmin, |p|)
    # before normalisation: the same steps as LaProp without clipping on clipped gradients
    gen = torch.Generator().manual_seed(0)
    params = [torch.nn.Parameter(torch.randn(4, 3, generator=gen)),
              torch.nn.Parameter(torch.zeros(5))]  # |p| = 0: pmin bounds the clip
    refs = [torch.nn.Parameter(p.detach().clone()) for p in params]
    opt = LaProp(params, lr=0.01, agc=0.3, pmin=1e-3, warmup=0)
    ref_opt = LaProp(refs, lr=0.01, agc=0.0, warmup=0)
    for scale in (10.0, 0.01, 3.0):  # clipped, not clipped, clipped
        for p, r in zip(params, refs, strict=True):
            g = scale * torch.randn(p.shape, generator=gen)
            p.grad = g.clone()
            bound = 0.3 * max(1e-3, float(r.detach().norm()))
            r.grad = g * min(1.0, bound / float(g.norm()))
        opt.step()
        ref_opt.step()
        for p, r in zip(params, refs, strict=True):
            torch.testing.assert_close(p.detach(), r.detach(), rtol=1e-5, atol=1e-7)
    assert not torch.equal(params[0].grad, refs[0].grad)  # the gradient itself is kept
    # warm-up: the learning rate ramps linearly
    r = torch.nn.Parameter(torch.zeros(1))
    opt = LaProp([r], lr=1.0, agc=0.0, warmup=4)
    r.grad = torch.ones(1)
    opt.step()
    assert r.item() == pytest.approx(-0.25)


# ----------------------------------------------------------------------------- Agent API
SMALL = dict(deter=64, hidden=32, units=32, cnn_depth=4, classes=4, stoch=4, blocks=2,
             warmup=0)


def _spaces(discrete: bool):
    obs = gym.spaces.Dict({
        "image": gym.spaces.Box(0, 255, (16, 16, 3), np.uint8),
        "agent_xy": gym.spaces.Box(0, 1, (2,), np.float32),
        "count": gym.spaces.Discrete(7),  # not usable: ignored
    })
    act = gym.spaces.Discrete(3) if discrete else gym.spaces.Box(
        np.array([0.0, -2.0], np.float32), np.array([1.0, 2.0], np.float32))
    return obs, act


def _batch(obs_space, act_space, b=3, t=6, seed=0):
    rng = np.random.default_rng(seed)
    batch = {"image": rng.integers(0, 256, (b, t, 16, 16, 3), dtype=np.uint8),
             "agent_xy": rng.random((b, t, 2), dtype=np.float32),
             "count": rng.integers(0, 7, (b, t)),
             "reward": rng.normal(size=(b, t)).astype(np.float32),
             "is_first": np.zeros((b, t), bool), "is_terminal": np.zeros((b, t), bool)}
    batch["is_first"][:, 0] = True
    batch["is_first"][0, 3] = True
    batch["is_terminal"][0, 2] = True
    batch["action"] = np.stack([np.stack([act_space.sample() for _ in range(t)])
                                for _ in range(b)])
    return batch


@pytest.mark.parametrize("discrete", [True, False])
def test_agent_policy_train_roundtrip(discrete):
    torch.manual_seed(0)
    obs_space, act_space = _spaces(discrete)
    cfg = AgentConfig.from_preset("tiny", **SMALL)
    agent = Agent(obs_space, act_space, cfg)
    assert agent.wm.encoder.img_keys == ["image"] and agent.wm.encoder.vec_keys == ["agent_xy"]
    n = 5
    obs = {k: np.stack([obs_space[k].sample() for _ in range(n)]) for k in obs_space}
    state = agent.initial_state(n)
    for i in range(3):
        action, state = agent.policy(obs, state, np.full(n, i == 0))
        if discrete:
            assert action.shape == (n,) and action.dtype == np.int64
            assert ((action >= 0) & (action < 3)).all()
        else:
            assert action.shape == (n, 2) and action.dtype == np.float32
            assert (action >= act_space.low).all() and (action <= act_space.high).all()
    batch = _batch(obs_space, act_space)
    metrics = agent.train(batch)
    for key in ("rec", "rew", "con", "dyn", "rep", "policy", "value", "repval"):
        assert np.isfinite(metrics[f"loss/{key}"])
    assert agent.step == 1
    # checkpoint round trip restores weights, optimiser, normaliser and step
    sd = agent.state_dict()
    other = Agent(obs_space, act_space, cfg)
    other.load_state_dict(sd)
    assert other.step == 1
    assert torch.equal(other.retnorm.corr, agent.retnorm.corr)
    for (k, a), b in zip(agent.slow_critic.items(), other.slow_critic.values(), strict=True):
        assert torch.equal(a, b), k
    torch.manual_seed(1)
    m1 = agent.train(batch)
    torch.manual_seed(1)
    m2 = other.train(batch)
    assert m1["loss/total"] == pytest.approx(m2["loss/total"], rel=1e-5)
    counts = agent.num_params()
    assert counts["total"] == counts["world_model"] + counts["actor"] + counts["critic"]


def test_agent_v1_and_backprop_variants():
    obs_space, act_space = _spaces(False)
    batch = _batch(obs_space, act_space)
    for over in (dict(v1=True), dict(backprop_dynamics=True)):
        agent = Agent(obs_space, act_space, AgentConfig.from_preset("tiny", **SMALL, **over))
        metrics = agent.train(batch)
        assert np.isfinite(metrics["loss/total"]), over
    assert list(Agent(obs_space, act_space, AgentConfig.from_preset(
        "tiny", **SMALL, v1=True)).opts) == ["wm", "actor", "critic"]


@pytest.mark.parametrize("rate, held, moved", [
    ("ac_lr", ("actor", "critic"), ("wm",)),         # the actor and critic together
    ("policy_lr", ("actor",), ("wm", "critic")),     # the actor alone
])
def test_a_rate_of_their_own_holds_only_those_nets(rate, held, moved):
    obs_space, act_space = _spaces(True)
    batch = _batch(obs_space, act_space)
    agent = Agent(obs_space, act_space, AgentConfig.from_preset(
        "tiny", **{**SMALL, "lr": 1e-3, rate: 0.0, "warmup": 0}))
    groups = agent.opts["all"].param_groups
    assert [g["lr"] for g in groups] == [1e-3, 0.0]
    nets = {"wm": agent.wm, "actor": agent.actor, "critic": agent.critic}
    assert len(groups[1]["params"]) == sum(len(list(nets[n].parameters())) for n in held)
    with torch.no_grad():  # a non-zero critic output, so its first update moves it
        agent.critic.net.out.weight.normal_(0.0, 0.1)
    before = {n: [p.detach().clone() for p in net.parameters()] for n, net in nets.items()}
    agent.train(batch)
    for n, net in nets.items():
        same = [torch.equal(a, p) for a, p in zip(before[n], net.parameters(), strict=True)]
        assert all(same) if n in held else not all(same), n


def test_a_world_model_head_start_trains_the_model_alone_first():
    obs_space, act_space = _spaces(True)
    batch = _batch(obs_space, act_space)
    agent = Agent(obs_space, act_space, AgentConfig.from_preset(
        "tiny", **{**SMALL, "lr": 1e-3, "warmup": 0, "wm_head_start": 2}))
    opt = agent.opts["all"]
    assert len(opt.param_groups) == 1  # the same layout (and checkpoints) as without one
    with torch.no_grad():  # a non-zero critic output, so its first update moves it
        agent.critic.net.out.weight.normal_(0.0, 0.1)
    nets = {"wm": agent.wm, "actor": agent.actor, "critic": agent.critic}

    def moved() -> tuple[dict[str, bool], dict[str, float]]:
        before = {n: [p.detach().clone() for p in net.parameters()] for n, net in nets.items()}
        metrics = agent.train(batch)
        return {n: not all(torch.equal(a, p) for a, p in zip(
            before[n], net.parameters(), strict=True)) for n, net in nets.items()}, metrics

    for _ in range(2):
        change, metrics = moved()
        assert change == {"wm": True, "actor": False, "critic": False}
        assert "loss/policy" not in metrics
    change, metrics = moved()
    assert change == {"wm": True, "actor": True, "critic": True}
    assert np.isfinite(metrics["loss/policy"])
    first = next(agent.actor.parameters())
    assert float(opt.state[first]["step"]) == 1  # bias-corrected from its own first step
    with pytest.raises(ValueError, match="wm_head_start"):
        AgentConfig.from_preset("tiny", wm_head_start=-1)


def test_agent_nonfinite_loss_is_named():
    obs_space, act_space = _spaces(True)
    agent = Agent(obs_space, act_space, AgentConfig.from_preset("tiny", **SMALL))
    batch = _batch(obs_space, act_space)
    batch["reward"][1, 2] = np.nan
    with pytest.raises(RuntimeError, match="rew"):
        agent.train(batch)


def test_config_errors_and_presets():
    assert set(PRESETS) == {"size1m", "tiny", "small", "medium", "large", "lab"}
    # the current code's size names resolve to the presets that follow them
    assert AgentConfig.from_preset("size12m") == AgentConfig.from_preset("small")
    assert AgentConfig.from_preset("size50m").deter == 4096
    with pytest.raises(ValueError, match="unknown agent preset"):
        AgentConfig.from_preset("huge")
    with pytest.raises(ValueError, match="unknown agent config key"):
        AgentConfig.from_preset("tiny", detr=3)
    obs_space, act_space = _spaces(True)
    with pytest.raises(ValueError, match="encoder key"):
        Agent(obs_space, act_space, AgentConfig.from_preset("tiny", **SMALL,
                                                            encoder_keys=("count",)))
    img_only = Agent(obs_space, act_space, AgentConfig.from_preset(
        "tiny", **SMALL, encoder_keys=("image",), decoder_keys=("image",)))
    assert img_only.obs_keys == ["image"]
    with pytest.raises(KeyError, match="lacks"):
        img_only.train({"image": np.zeros((1, 2, 16, 16, 3), np.uint8)})


def test_imagination_trains_the_actor_from_one_evaluation_per_state():
    # REINFORCE: the rollout runs without a graph and the policy is evaluated again over
    # the trajectory, so the policy loss reaches the actor (and only the actor)
    obs_space, act_space = _spaces(True)
    agent = Agent(obs_space, act_space, AgentConfig.from_preset("tiny", **SMALL))
    deter = torch.randn(4, agent.cfg.deter)
    stoch = agent.wm.rssm.sample(agent.wm.rssm.prior_logp(deter)).detach()
    losses, _, _ = agent._imagine(deter, stoch, torch.zeros(4, dtype=torch.bool))
    losses["policy"].backward()
    assert all(p.grad is not None for p in agent.actor.parameters())
    assert all(p.grad is None for p in agent.wm.parameters())


@pytest.mark.parametrize("slow_target", [False, True])
def test_imagined_returns_bootstrap_from_the_critic_unless_slow_target(monkeypatch,
                                                                       slow_target):
    # the critic predicts ~5 everywhere, its slow copy 0: the returns' bootstrap and the
    # actor's baseline are the critic's (the reference's slowtar=False) or, with
    # slow_target, the slow copy's
    import microdreamer.agent.agent as agent_module

    obs_space, act_space = _spaces(True)
    agent = Agent(obs_space, act_space, AgentConfig.from_preset(
        "tiny", **SMALL, slow_target=slow_target))
    bins = agent.critic.bins
    near_5 = int(torch.argmin((bins - symlog(torch.tensor(5.0))).abs()))
    with torch.no_grad():
        agent.critic.net.out.bias[near_5] = 50
    seen = []
    real = agent_module.lambda_return

    def spy(rew, live, value, lam, *rest):
        seen.append(value.detach().clone())
        return real(rew, live, value, lam, *rest)

    monkeypatch.setattr(agent_module, "lambda_return", spy)
    deter = torch.randn(4, agent.cfg.deter)
    stoch = agent.wm.rssm.sample(agent.wm.rssm.prior_logp(deter)).detach()
    agent._imagine(deter, stoch, torch.zeros(4, dtype=torch.bool))
    want = 0.0 if slow_target else float(symexp(bins[near_5]))  # the bin nearest 5
    assert abs(want - (0.0 if slow_target else 5.0)) < 0.5
    torch.testing.assert_close(seen[0], torch.full_like(seen[0], want), atol=1e-3, rtol=1e-3)


def test_replay_value_from_the_imagined_start_equals_critics_on_the_replay():
    # the replay's states are the imagination's start states, so the replay value reuses
    # the critics evaluated there; check against both critics run on the replay's features
    torch.manual_seed(1)
    obs_space, act_space = _spaces(True)
    agent = Agent(obs_space, act_space, AgentConfig.from_preset("tiny", **SMALL))
    with torch.no_grad():  # non-zero output layers: every critic layer gets a gradient,
        agent.critic.net.out.weight.normal_(0.0, 0.1)  # and the slow value is not 0
        agent.slow_critic["net.out.weight"].normal_(0.0, 0.1)
    data = agent._prep(_batch(obs_space, act_space))
    _, deters, stochs, _ = agent.wm.loss(data["obs"], data["action"], data["reward"],
                                         data["is_first"], data["is_terminal"])
    deters, stochs = deters.detach(), stochs.detach()
    b, t = data["reward"].shape
    _, _, start = agent._imagine(deters.flatten(0, 1), stochs.flatten(0, 1),
                                 data["is_terminal"].flatten())
    shared = agent._replay_value(data, start)
    grads = torch.autograd.grad(shared, list(agent.critic.parameters()), allow_unused=True)

    cfg, critic = agent.cfg, agent.critic
    feat = agent.wm.feat(deters, stochs)
    logits = critic(feat[:, :-1])
    with torch.no_grad():
        slow = critic.mean(torch.func.functional_call(critic, agent.slow_critic, (feat,)))
    last = torch.cat([data["is_first"][:, 1:], torch.zeros_like(data["is_first"][:, :1])],
                     1).float()
    live = (~data["is_terminal"]).float() * cfg.gamma
    ret = lambda_return(data["reward"], live, start["ret"].view(b, t), cfg.return_lambda,
                        last)
    direct = ((1.0 - last[:, :-1])
              * twohot_loss(logits, ret, critic.bins, slow[:, :-1], cfg.slow_reg)).mean()
    want = torch.autograd.grad(direct, list(critic.parameters()), allow_unused=True)
    torch.testing.assert_close(shared, direct, rtol=1e-5, atol=1e-6)
    for g, w in zip(grads, want, strict=True):
        if w is None:
            assert g is None
        else:
            torch.testing.assert_close(g, w, rtol=1e-4, atol=1e-6)


@pytest.mark.skipif(not cpu_bf16_supported(), reason="CPU without native bf16")
def test_bf16_autocast_on_cpu_trains_with_finite_losses():
    obs_space, act_space = _spaces(True)
    agent = Agent(obs_space, act_space, AgentConfig.from_preset("tiny", **SMALL, amp="bf16"))
    metrics = agent.train(_batch(obs_space, act_space))
    assert np.isfinite(metrics["loss/total"])
    action, _ = agent.policy({k: np.stack([obs_space[k].sample()] * 2) for k in obs_space},
                             None, np.ones(2, bool))
    assert action.shape == (2,)


def test_unsupported_precision_is_a_clear_error():
    obs_space, act_space = _spaces(True)
    with pytest.raises(ValueError, match="fp16"):
        Agent(obs_space, act_space, AgentConfig.from_preset("tiny", **SMALL, amp="fp16"))
    with pytest.raises(ValueError, match="amp must be"):
        Agent(obs_space, act_space, AgentConfig.from_preset("tiny", **SMALL, amp="int8"))


def test_keep_freed_memory_is_idempotent():
    assert keep_freed_memory() == keep_freed_memory()


@pytest.mark.parametrize("transposed", [False, True])
@pytest.mark.parametrize("kernel", [3, 4, 5])
def test_strided_conv_shortcuts_equal_autograd(kernel, transposed):
    torch.manual_seed(0)
    f = torch.nn.functional
    pad, outpad = (kernel - 1) // 2, (kernel % 2 if transposed else 0)
    cin, cout = 5, 7
    x = torch.randn(3, cin, 4, 4, dtype=torch.float64, requires_grad=True)
    shape = (cin, cout, kernel, kernel) if transposed else (cout, cin, kernel, kernel)
    w = torch.randn(*shape, dtype=torch.float64, requires_grad=True)
    b = torch.randn(cout, dtype=torch.float64, requires_grad=True)
    ref = (f.conv_transpose2d(x, w, b, 2, pad, outpad) if transposed
           else f.conv2d(x, w, b, 2, pad))
    g = torch.randn_like(ref)
    ref_grads = torch.autograd.grad(ref, [x, w, b], g)
    subpixel_options = [False, True] if transposed and kernel == 4 else [False]
    for gemm_wgrad in (False, True):
        for subpixel in subpixel_options:
            out = _StridedConv.apply(x, w, b, transposed, pad, outpad, gemm_wgrad, subpixel)
            torch.testing.assert_close(out, ref)
            for got, want in zip(torch.autograd.grad(out, [x, w, b], g), ref_grads,
                                 strict=True):
                torch.testing.assert_close(got, want)


def test_image_deconv_bias_gradient_of_a_channels_last_float32_map():
    torch.manual_seed(0)
    x = torch.randn(6, 8, 8, 8).contiguous(memory_format=torch.channels_last)
    x.requires_grad_()
    w = torch.randn(8, 3, 4, 4, requires_grad=True)
    b = torch.randn(3, requires_grad=True)
    out = _StridedConv.apply(x, w, b, True, 1, 0, False, True)
    g = torch.randn(out.shape).contiguous(memory_format=torch.channels_last)
    got = torch.autograd.grad(out, [x, w, b], g)
    want = torch.autograd.grad(torch.nn.functional.conv_transpose2d(x, w, b, 2, 1),
                               [x, w, b], g)
    for a, c in zip(got, want, strict=True):
        torch.testing.assert_close(a, c, rtol=1e-4, atol=1e-4)


def test_conv_nets_pick_their_shortcuts_and_match_onednn_in_bf16():
    enc = ConvEncoder(3, 64, 8, (1, 2, 4, 8))
    dec = ConvDecoder(40, 3, 64, 8, (1, 2, 4, 8))
    convs = [m for m in enc.net if isinstance(m, StridedConv2d)]
    deconvs = [m for m in dec.net if isinstance(m, StridedConvTranspose2d)]
    assert [c.gemm_wgrad for c in convs] == [False, False, False, True]  # the 4x4 one
    assert [c.gemm_wgrad for c in deconvs] == [True, False, False, False]
    assert [c.subpixel for c in deconvs] == [False, False, False, True]  # the image layer
    if not cpu_bf16_supported():
        pytest.skip("this CPU has no native bf16")
    torch.manual_seed(0)
    f = torch.nn.functional
    for conv, reference in [
            (StridedConv2d(16, 32, 4, 1, gemm_wgrad=True),
             lambda x, w, b: f.conv2d(x, w, None, 2, 1)),
            (StridedConvTranspose2d(32, 16, 4, 1, 0, bias=False, gemm_wgrad=True),
             lambda x, w, b: f.conv_transpose2d(x, w, None, 2, 1)),
            (StridedConvTranspose2d(32, 3, 4, 1, 0, bias=True, subpixel=True),
             lambda x, w, b: f.conv_transpose2d(x, w, b, 2, 1))]:
        x = torch.randn(64, conv.in_channels, 8, 8).contiguous(
            memory_format=torch.channels_last).requires_grad_()
        params = [x, conv.weight] + ([conv.bias] if conv.bias is not None else [])
        g = torch.randn_like(reference(x, conv.weight, conv.bias))
        with torch.autocast("cpu", dtype=torch.bfloat16):
            got = conv(x)
            ref = reference(x, conv.weight, conv.bias)
        assert got.dtype == ref.dtype == torch.bfloat16
        assert got.grad_fn.name().endswith("_StridedConvBackward")
        torch.testing.assert_close(got.float(), ref.float(), rtol=0.02, atol=0.05)
        for a, b in zip(torch.autograd.grad(got, params, g),
                        torch.autograd.grad(ref, params, g), strict=True):
            assert a.dtype == b.dtype
            assert float((a - b).abs().max() / b.abs().max()) < 0.02
