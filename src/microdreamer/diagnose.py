"""World-model diagnostics: does the model know what the actor is optimising?

Four checks on fresh episodes of the agent's own (sampled) policy:

* ``reconstruction``: decoder error of each vector key from the posterior (mean absolute
  error in the key's units) and the image MSE, i.e. whether the latent kept the state.
* ``reward``: the reward head's mean prediction against the real mean, per reward class
  (``low`` r <= -1, e.g. collisions; ``high`` r >= 1, e.g. reaching the target; ``mid``
  otherwise), and ``auc``: how often a step of the class is predicted below (``low``) or
  above (``high``) a step outside it (0.5: not told apart). The head learns the expected
  reward, so where an event is random given what the agent saw (a push near a wall is
  blocked or not by the swarm's random motion), its steps are predicted between the
  event's reward and the rest even by a perfect model: ``auc`` and the first-step check
  below say whether the model knows the event's odds.
* ``imagination``: at sampled states, for each candidate action (every discrete action,
  or ``candidates`` random ones of a Box), the model's discounted H-step return (take the
  action, then follow the policy in imagination) against the real one (deep copies of the
  environment, same action, then the same policy; each copy's random motion reseeded
  where the env can, so the real figure is a mean over it). Their per-state Pearson
  correlation over actions tells model exploitation (low) from actor problems (high, yet
  bad policy). The same for the next step's reward alone (``first_reward``, pooled over
  states and actions): the model's prediction against the real mean over the copies, i.e.
  the expected reward. Under a latency longer than a step (the bench's 5 frames at 4
  frames a step) it is settled by the commands already sent, whatever the action tried.
  With discrete actions, ``actor`` says whether the policy takes the action that is best
  by these returns: in how many states its most probable action is the model's best and
  the real best, and its mean ``regret`` (the real best return less that of its action).
  A good model (high correlation) with a large regret is an actor that does not use it.

* ``actions``: how often the sampled policy took each discrete action over the episodes.
  One action in nearly every step, whatever the state (``top_share`` >= 0.9), is a policy
  collapsed onto that action, not a plan: how the shipped defaults collected 1,000-4,500
  env steps after the random prefill on every registered env (README, "Learning").

:func:`world_model_curve` asks the reconstruction question over training instead: how
many world-model updates on the random prefill alone it takes to learn each key (the
head start's size; ``benchmarks/world_model_curve.py``).

This is how the maze's learning problem was found (``README`` and the issue notes): at a
reconstruction scale of 1 the vector model kept ~6 px of position and imagined returns
correlated with real ones at ~0.1.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
import torch
from scipy.stats import mannwhitneyu

from .agent import Agent
from .agent.nets import twohot_mean

if TYPE_CHECKING:
    from .train import Trainer


def _auc(inside: np.ndarray, outside: np.ndarray) -> float | None:
    """P(a score of ``inside`` > one of ``outside``), ties counted half (Mann-Whitney U)."""
    if not len(inside) or not len(outside):
        return None
    with np.errstate(invalid="ignore"):  # all ties: the p-value's variance is 0, U is fine
        u = mannwhitneyu(inside, outside).statistic
    return float(u / (len(inside) * len(outside)))


def _episode(agent: Agent, env: gym.Env, seed: int, keep_at: set[int],
             act: Callable | None = None) -> tuple[dict[str, np.ndarray], dict[int, tuple]]:
    """One sampled-policy episode (or one of ``act(obs, state, is_first)``, the agent's
    ``policy`` signature) as a (1, T) batch, plus step -> (env copy, obs, agent state,
    is_first) at the steps in ``keep_at`` that it reaches (before the agent acts)."""
    act = act or agent.policy
    obs, _ = env.reset(seed=seed)
    state, first = None, np.array([True])
    steps: dict[str, list] = {k: [] for k in agent.obs_keys}
    rewards, actions, firsts, terms = [0.0], [None], [True], [False]
    kept = {}
    for t in range(10**6):
        for k in agent.obs_keys:
            steps[k].append(obs[k])
        if t in keep_at:
            kept[t] = (copy.deepcopy(env), obs, state, first.copy())
        action, state = act({k: v[None] for k, v in obs.items()}, state, first)
        obs, r, term, trunc, _ = env.step(action[0])
        first = np.array([False])
        if term or trunc:
            break
        rewards.append(float(r))
        actions.append(action[0])
        firsts.append(False)
        terms.append(False)
    # the final observation (after the last action) closes the sequence
    for k in agent.obs_keys:
        steps[k].append(obs[k])
    rewards.append(float(r))
    actions.append(action[0])
    firsts.append(False)
    terms.append(bool(term))
    actions[0] = np.zeros_like(actions[1])
    batch = {k: np.stack(v)[None] for k, v in steps.items()}
    batch.update(action=np.stack(actions)[None], reward=np.asarray(rewards, np.float32)[None],
                 is_first=np.asarray(firsts)[None], is_terminal=np.asarray(terms)[None])
    return batch, kept


@torch.no_grad()
def _posterior_report(agent: Agent, batches: list[dict[str, np.ndarray]]) -> dict[str, Any]:
    wm = agent.wm
    errors: dict[str, list[float]] = {}
    real, pred = [], []
    for batch in batches:
        data = agent._prep(batch)
        _, deters, stochs, _ = wm.loss(data["obs"], data["action"], data["reward"],
                                       data["is_first"], data["is_terminal"])
        feat = wm.feat(deters, stochs).flatten(0, 1)
        decoded = wm.decoder.predict(feat)
        for key, value in decoded.items():
            target = data["obs"][key].flatten(0, 1).float()
            if key in wm.decoder.img_keys:
                errors.setdefault(f"{key}_mse", []).append(
                    float(((value - target / 255.0) ** 2).mean()))
            else:
                errors.setdefault(f"{key}_mae", []).append(float((value - target).abs().mean()))
        real.append(batch["reward"][0, 1:])
        pred.append(twohot_mean(wm.reward(feat), wm.bins).view(-1)[1:].numpy())
    real_r, pred_r = np.concatenate(real), np.concatenate(pred)
    classes = {"low": real_r <= -1.0, "high": real_r >= 1.0}
    classes["mid"] = ~(classes["low"] | classes["high"])
    sign = {"low": -1.0, "high": 1.0}
    # ranked at 1e-5 reward units: below that the spread is float rounding (an untrained,
    # zero-initialised reward head predicts ~1e-7), not a ranking
    ranked = np.round(pred_r, 5)
    reward = {name: {"steps": int(m.sum()),
                     "real_mean": float(real_r[m].mean()) if m.any() else None,
                     "pred_mean": float(pred_r[m].mean()) if m.any() else None,
                     "auc": (_auc(sign[name] * ranked[m], sign[name] * ranked[~m])
                             if name in sign else None)}
              for name, m in classes.items()}
    return {"reconstruction": {k: float(np.mean(v)) for k, v in errors.items()},
            "reward": reward}


def _candidates(agent: Agent, count: int, rng: np.random.Generator) -> list[np.ndarray]:
    space = agent.act_space
    if isinstance(space, gym.spaces.Discrete):
        return [np.int64(space.start + i) for i in range(int(space.n))]
    return [rng.uniform(space.low, space.high).astype(np.float32) for _ in range(count)]


@torch.no_grad()
def _imagined_return(agent: Agent, state: dict, action: np.ndarray, horizon: int,
                     rollouts: int) -> tuple[float, float]:
    """The model's mean discounted return and its first step's predicted reward."""
    wm, rssm, gamma = agent.wm, agent.wm.rssm, agent.cfg.gamma
    deter = state["deter"].repeat(rollouts, 1)
    stoch = state["stoch"].repeat(rollouts, 1)
    act = agent._to_model(torch.as_tensor(np.asarray(action))).reshape(1, -1).repeat(rollouts, 1)
    ret, live = torch.zeros(rollouts), torch.ones(rollouts)
    first = 0.0
    for h in range(horizon):
        deter, stoch = rssm.img_step(deter, stoch, rssm.action_in(act))
        feat = wm.feat(deter, stoch)
        reward = twohot_mean(wm.reward(feat), wm.bins)
        if h == 0:
            first = float(reward.mean())
        ret += live * gamma**h * reward
        live = live * torch.sigmoid(wm.cont(feat).squeeze(-1).float())
        act = agent.actor.sample(agent.actor.dist(feat))
    return float(ret.mean()), first


def _real_return(agent: Agent, env: gym.Env, state: dict, action: np.ndarray, horizon: int,
                 rollouts: int, seed: int = 0) -> tuple[float, float]:
    """Mean discounted return and mean first reward over ``rollouts`` copies of ``env``;
    an env with ``reseed_noise`` draws each copy's noise from ``seed + rollout``."""
    gamma, total, first = agent.cfg.gamma, 0.0, 0.0
    first_action = agent._to_model(torch.as_tensor(np.asarray(action))).reshape(1, -1)
    for i in range(rollouts):
        sim = copy.deepcopy(env)
        reseed = getattr(sim.unwrapped, "reseed_noise", None)
        if reseed is not None:
            reseed(seed + i)
        st = {"deter": state["deter"], "stoch": state["stoch"], "action": first_action}
        act, ret = action, 0.0
        for h in range(horizon):
            obs, r, term, trunc, _ = sim.step(act)
            ret += gamma**h * float(r)
            if h == 0:
                first += float(r)
            if term or trunc:
                break
            a, st = agent.policy({k: v[None] for k, v in obs.items()}, st, np.array([False]))
            act = a[0]
        total += ret
    return total / rollouts, first / rollouts


@torch.no_grad()
def _policy_probs(agent: Agent, state: dict) -> list[float] | None:
    """The actor's probability of each discrete action at ``state`` (None: continuous)."""
    if not agent.actor.discrete:
        return None
    feat = agent.wm.feat(state["deter"], state["stoch"])
    return agent.actor.dist(feat)[0].exp()[0].tolist()


def _actor_report(per_state: list[dict[str, Any]]) -> dict[str, Any] | None:
    """How the actor's most probable action ranks by the model's and the real returns."""
    rows = [s for s in per_state if s["policy"] is not None]
    if not rows:
        return None
    picks = [(int(np.argmax(s["policy"])), s) for s in rows]
    return {"states": len(rows),
            "picks_model_best": sum(p == int(np.argmax(s["model"])) for p, s in picks),
            "picks_real_best": sum(p == int(np.argmax(s["real"])) for p, s in picks),
            "regret": float(np.mean([max(s["real"]) - s["real"][p] for p, s in picks]))}


#: the share of steps on one action above which the summary calls the policy collapsed
COLLAPSED_SHARE = 0.9


def _action_report(agent: Agent, batches: list[dict[str, np.ndarray]]
                   ) -> dict[str, Any] | None:
    """Counts of the discrete actions the sampled policy took (None: continuous)."""
    space = agent.act_space
    if not isinstance(space, gym.spaces.Discrete):
        return None
    # each batch's first action is the padding before the first step
    taken = np.concatenate([b["action"][0, 1:] for b in batches]).astype(np.int64)
    counts = np.bincount(taken - int(space.start), minlength=int(space.n))
    top = int(np.argmax(counts))
    return {"steps": int(counts.sum()), "counts": counts.tolist(),
            "top": top + int(space.start), "top_share": float(counts[top] / counts.sum())}


def _corr(a: list[float], b: list[float]) -> float | None:
    # a spread below 1e-6 reward units is float rounding (an untrained, zero-initialised
    # reward head predicts ~1e-7), not a ranking of the actions
    if len(a) < 2 or np.std(a) <= 1e-6 or np.std(b) <= 1e-6:
        return None
    return float(np.corrcoef(a, b)[0, 1])


def diagnose(agent: Agent, env: gym.Env, episodes: int = 3, states: int = 8,
             horizon: int = 6, rollouts: int = 8, candidates: int = 8, seed: int = 0
             ) -> dict[str, Any]:
    """Run the four checks of this module's docstring; returns a JSON-ready report.

    ``states`` states are taken at evenly spaced steps of the first half of the episode
    limit, from the first episode that reaches each step; each costs
    ``len(actions) * rollouts * horizon`` env steps for the real returns.
    """
    if episodes < 1 or states < 0 or horizon < 1 or rollouts < 1:
        raise ValueError("diagnose needs episodes >= 1, states >= 0, horizon >= 1, "
                         "rollouts >= 1")
    rng = np.random.default_rng(seed)
    max_steps = getattr(env.unwrapped, "max_steps", None) or 100
    keep_at = {int(i) for i in np.linspace(0, max(0, int(max_steps) // 2), states)}
    batches, kept = [], {}
    for ep in range(episodes):
        # a step that an episode ends before is taken from the next one
        batch, k = _episode(agent, env, seed + ep, keep_at - kept.keys())
        batches.append(batch)
        kept.update(k)
    report = _posterior_report(agent, batches)
    report["episodes"] = {"count": episodes,
                          "mean_length": float(np.mean([b["reward"].shape[1] - 1
                                                        for b in batches])),
                          "mean_return": float(np.mean([b["reward"][0, 1:].sum()
                                                        for b in batches]))}
    report["actions"] = _action_report(agent, batches)
    per_state = []
    for i, (sim, obs, prev_state, first) in enumerate(kept[t] for t in sorted(kept)):
        # the agent's posterior at this observation (what it acts from)
        _, st = agent.policy({k: v[None] for k, v in obs.items()}, prev_state, first)
        acts = _candidates(agent, candidates, rng)
        model, model_r = zip(*[_imagined_return(agent, st, a, horizon, rollouts)
                               for a in acts], strict=True)
        real, real_r = zip(*[_real_return(agent, sim, st, a, horizon, rollouts,
                                          seed=seed + 1000 * i) for a in acts], strict=True)
        per_state.append({"model": list(model), "real": list(real),
                          "corr": _corr(model, real),
                          "abs_error": float(np.mean(np.abs(np.subtract(model, real)))),
                          "first_reward_model": list(model_r),
                          "first_reward_real": list(real_r),
                          "policy": _policy_probs(agent, st)})
    corrs = [s["corr"] for s in per_state if s["corr"] is not None]
    pooled_model = [r for s in per_state for r in s["first_reward_model"]]
    pooled_real = [r for s in per_state for r in s["first_reward_real"]]
    report["imagination"] = {
        "horizon": horizon, "rollouts": rollouts, "states": len(per_state),
        "mean_corr": float(np.mean(corrs)) if corrs else None,
        "mean_abs_error": (float(np.mean([s["abs_error"] for s in per_state]))
                           if per_state else None),
        # every (state, action) pooled: within a state the actions often pay the same
        "first_reward": {"corr": _corr(pooled_model, pooled_real),
                         "abs_error": (float(np.mean(np.abs(np.subtract(pooled_model,
                                                                         pooled_real))))
                                       if per_state else None)},
        "actor": _actor_report(per_state),
        "per_state": per_state}
    return report


def world_model_curve(trainer: Trainer, updates: int, every: int = 50, episodes: int = 8,
                      seed: int = 0) -> dict[str, Any]:
    """How fast the world model learns the state from the random prefill alone: the
    trainer's prefill is collected (its random policy, its replay), then ``updates``
    world-model-only updates run as in the head start (``Trainer.train_step``), and every
    ``every`` updates the posterior's decoder error (:func:`diagnose`'s reconstruction and
    reward checks) is scored on ``episodes`` held-out random-policy episodes.

    ``spread``: each vector key's mean absolute deviation from its mean over the held-out
    steps, the error of the best constant guess, which a model that has not yet learned
    the key sits at. The trainer's ``agent.wm_head_start`` must cover ``updates``, so that
    neither the actor nor the critic trains meanwhile.
    """
    from .train import Collector, make_env

    if updates < 1 or every < 1 or episodes < 1:
        raise ValueError("world_model_curve needs updates, every and episodes >= 1")
    if trainer.head_start_left() < updates:
        raise ValueError(f"the agent's wm_head_start ({trainer.agent_cfg.wm_head_start}) "
                         f"must be at least updates={updates}, so that only the world model "
                         "trains; set agent.wm_head_start")
    agent, cfg = trainer.agent, trainer.cfg
    collector = Collector(trainer, trainer.policy_fn(agent))
    try:
        while trainer.env_steps < cfg.prefill or \
                not trainer.replay.holds_window(trainer.batch_length):
            collector.step()
    finally:
        collector.close()
    env = make_env(cfg)
    env.action_space.seed(seed)

    def random_act(obs: dict, state: Any, is_first: np.ndarray) -> tuple[np.ndarray, Any]:
        return np.asarray(env.action_space.sample())[None], state

    try:
        # seeds far from the prefill's (cfg.seed + i), so no held-out episode is a replayed one
        held_out = [_episode(agent, env, 10**6 + seed + ep, set(), random_act)[0]
                    for ep in range(episodes)]
    finally:
        env.close()
    spread = {}
    for key in agent.obs_keys:
        values = np.concatenate([b[key][0] for b in held_out]).astype(np.float64)
        if values.ndim == 2:  # vectors; images are scored by their MSE alone
            spread[f"{key}_mae"] = float(np.abs(values - values.mean(0)).mean())
    curve, started = [], time.perf_counter()
    for done in range(updates + 1):
        if done % every == 0 or done == updates:
            report = _posterior_report(agent, held_out)
            curve.append({"updates": done, "wall_s": round(time.perf_counter() - started, 2),
                          **report["reconstruction"],
                          **{f"reward_{name}_auc": r["auc"]
                             for name, r in report["reward"].items() if r["auc"] is not None}})
        if done < updates:
            trainer.train_step()
    return {"prefill_steps": trainer.env_steps, "held_out_steps":
            int(sum(b["reward"].shape[1] for b in held_out)), "spread": spread, "curve": curve}


def updates_to_learn(result: dict[str, Any], key: str, fraction: float = 0.5) -> int | None:
    """The first scored update count of a :func:`world_model_curve` result at which
    ``key``'s error is at most ``fraction`` of its constant guess's (``spread``); None if
    the curve never gets there."""
    bound = fraction * result["spread"][key]
    return next((p["updates"] for p in result["curve"] if p[key] <= bound), None)


def summary_lines(report: dict[str, Any]) -> list[str]:
    """Human-readable lines of a :func:`diagnose` report."""
    lines = [f"episodes: {report['episodes']['count']}, mean length "
             f"{report['episodes']['mean_length']:.0f}, mean return "
             f"{report['episodes']['mean_return']:.2f}"]
    acts = report.get("actions")
    if acts:
        collapsed = (": the same action whatever the state, a collapsed policy"
                     if acts["top_share"] >= COLLAPSED_SHARE else "")
        lines.append(f"actions taken: {acts['top']} most often, in {acts['top_share']:.0%} "
                     f"of {acts['steps']} steps{collapsed}")
    for key, err in report["reconstruction"].items():
        lines.append(f"decoder {key}: {err:.4g}")
    for name, r in report["reward"].items():
        if r["steps"]:
            auc = "" if r.get("auc") is None else f", told apart from the rest {r['auc']:.2f}"
            lines.append(f"reward {name} ({r['steps']} steps): real {r['real_mean']:+.3f}, "
                         f"predicted {r['pred_mean']:+.3f}{auc}")
    im = report["imagination"]
    if im["states"]:
        corr = "n/a" if im["mean_corr"] is None else f"{im['mean_corr']:+.2f}"
        lines.append(f"imagined vs real {im['horizon']}-step return over actions: mean "
                     f"correlation {corr}, mean abs error {im['mean_abs_error']:.3f} "
                     f"({im['states']} states)")
        fr = im["first_reward"]
        corr = "n/a" if fr["corr"] is None else f"{fr['corr']:+.2f}"
        lines.append(f"first-step reward, predicted vs real mean over the copies: "
                     f"correlation {corr}, mean abs error {fr['abs_error']:.3f}")
        actor = im.get("actor")
        if actor:
            lines.append(f"actor's most probable action: the model's best in "
                         f"{actor['picks_model_best']} of {actor['states']} states, the real "
                         f"best in {actor['picks_real_best']}; real {im['horizon']}-step "
                         f"return below the best by {actor['regret']:.3f}")
    return lines
