"""The DreamerV3 agent: batched policy, one-call training update, checkpoint state."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from . import kernels
from .behavior import Actor, Critic, PercentileNorm, lambda_return
from .nets import twohot_loss, twohot_mean
from .onehot import OneHot
from .optim import LaProp
from .presets import AgentConfig
from .runtime import cpu_bf16_supported, keep_freed_memory
from .world_model import WorldModel

State = dict[str, torch.Tensor]


@contextlib.contextmanager
def frozen(*modules: nn.Module) -> Iterator[None]:
    """Use the modules' weights without tracking their gradients (weight-tied frozen view).

    Gradients still flow *through* the modules to their inputs, e.g. from imagined returns
    back to the actions when the actor is trained by backpropagating through dynamics.
    """
    params = [p for m in modules for p in m.parameters() if p.requires_grad]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in params:
            p.requires_grad_(True)


class Agent:
    """DreamerV3: world model + actor-critic learned in imagination.

    The agent sees Gymnasium spaces only. ``obs_space`` is a ``Dict`` (uint8 HxWxC images go
    to the CNN, 1-d float vectors to the MLP, other keys are ignored); ``act_space`` is
    ``Discrete`` or a 1-d ``Box``.

    Batch convention for :meth:`train` (all arrays (B, T, ...)): ``action[:, t]`` is the
    action that produced obs ``t`` (ignored where ``is_first``), in environment units as
    returned by :meth:`policy`; ``reward[:, t]`` came with obs ``t``; ``is_terminal[:, t]``
    marks a terminal obs ``t``.
    """

    def __init__(self, obs_space: gym.spaces.Dict, act_space: gym.spaces.Space,
                 cfg: AgentConfig | None = None, device: str | torch.device = "cpu") -> None:
        self.cfg = cfg = cfg or AgentConfig()
        self.device = torch.device(device)
        if not isinstance(obs_space, gym.spaces.Dict):
            raise TypeError(f"obs_space must be gymnasium.spaces.Dict, got {type(obs_space)}")
        self.obs_space, self.act_space = obs_space, act_space
        if isinstance(act_space, gym.spaces.Discrete):
            self.discrete, self.act_dim = True, int(act_space.n)
            self._act_start = int(act_space.start)
        elif isinstance(act_space, gym.spaces.Box) and len(act_space.shape) == 1:
            self.discrete, self.act_dim = False, int(act_space.shape[0])
            low, high = act_space.low.astype(np.float64), act_space.high.astype(np.float64)
            self._bounded = bool(np.all(np.isfinite(low)) and np.all(np.isfinite(high)))
            self._low = torch.as_tensor(low, dtype=torch.float32, device=self.device)
            self._high = torch.as_tensor(high, dtype=torch.float32, device=self.device)
        else:
            raise TypeError(f"act_space must be Discrete or a 1-d Box, got {act_space}")

        self.wm = WorldModel(obs_space, self.act_dim, cfg)
        feat = self.wm.feat_dim
        self.actor = Actor(feat, self.act_dim, self.discrete, cfg)
        self.critic = Critic(feat, cfg)
        self.retnorm = PercentileNorm(cfg.retnorm_decay, cfg.retnorm_limit, cfg.retnorm_perc)
        self.nets = nn.ModuleDict(
            {"wm": self.wm, "actor": self.actor, "critic": self.critic, "retnorm": self.retnorm})
        self.nets.to(self.device)
        # slow critic: EMA weights evaluated with the critic's own module (no deep copy)
        self.slow_critic = {k: v.detach().clone() for k, v in self.critic.named_parameters()}
        self.obs_keys = sorted(set(self.wm.encoder.img_keys + self.wm.encoder.vec_keys
                                   + self.wm.decoder.img_keys + self.wm.decoder.vec_keys))
        self.enc_keys = self.wm.encoder.img_keys + self.wm.encoder.vec_keys
        self.step = 0
        self._make_optimizers()
        self._amp = self._amp_dtype(cfg.amp)
        if self.device.type == "cpu" and cfg.cpu_keep_memory:
            keep_freed_memory()
        kernels.use_compiled(cfg.fused_norm)
        self._rollout = kernels.StaticCompiled(self._rollout_step)
        self._scaler = torch.amp.GradScaler("cuda") if self._amp == torch.float16 else None
        if cfg.compile:
            self.wm.encoder.compile()
            self.wm.decoder.compile()
            self.wm.rssm.core = torch.compile(self.wm.rssm.core)

    # ------------------------------------------------------------------ setup
    def _make_optimizers(self) -> None:
        cfg = self.cfg
        if cfg.optimizer == "laprop":
            # One optimiser; ac_lr (actor and critic) and policy_lr (the actor alone) put
            # those in groups of their own so the policy can move slower than the models.
            critic_lr = cfg.ac_lr if cfg.ac_lr is not None else cfg.lr
            actor_lr = cfg.policy_lr if cfg.policy_lr is not None else critic_lr
            groups: list[dict] = []
            # in this order, so that the groups (and checkpoints) stay as they were
            for params, lr in ((self.wm.parameters(), cfg.lr),
                               (self.actor.parameters(), actor_lr),
                               (self.critic.parameters(), critic_lr)):
                same = next((g for g in groups if g["lr"] == lr), None)
                if same is None:
                    groups.append({"params": list(params), "lr": lr})
                else:
                    same["params"] += list(params)
            self.opts = {"all": LaProp(groups, cfg.lr, (cfg.beta1, cfg.beta2), cfg.eps,
                                       cfg.agc, warmup=cfg.warmup)}
        else:  # v1: Adam with per-module learning rates and global-norm clipping
            self.opts = {
                "wm": torch.optim.Adam(self.wm.parameters(), cfg.wm_lr, eps=cfg.adam_eps),
                "actor": torch.optim.Adam(self.actor.parameters(), cfg.actor_lr,
                                          eps=cfg.adam_eps),
                "critic": torch.optim.Adam(self.critic.parameters(), cfg.critic_lr,
                                           eps=cfg.adam_eps),
            }

    def _amp_dtype(self, amp: str | None) -> torch.dtype | None:
        if amp is None:
            return None
        if amp not in ("bf16", "fp16"):
            raise ValueError(f"amp must be None, 'bf16' or 'fp16', not {amp!r}")
        if self.device.type == "cuda":
            return {"bf16": torch.bfloat16, "fp16": torch.float16}[amp]
        if self.device.type == "cpu" and amp == "bf16":
            if not cpu_bf16_supported():
                raise ValueError("amp='bf16' on CPU needs native bf16 (AVX512-BF16 or AMX), "
                                 "which this CPU lacks; leave amp unset for float32")
            return torch.bfloat16
        raise ValueError(f"amp={amp!r} is not supported on {self.device.type}; use 'bf16' "
                         "(CPU with native bf16, CUDA) or 'fp16' (CUDA)")

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self._amp is None:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=self._amp)

    # ------------------------------------------------------------------ spaces
    def _to_env(self, action: torch.Tensor) -> np.ndarray:
        if self.discrete:
            return (action.argmax(-1) + self._act_start).cpu().numpy().astype(np.int64)
        if self._bounded:
            action = self._low + (action + 1.0) * 0.5 * (self._high - self._low)
        return action.cpu().numpy().astype(np.float32)

    def _to_model(self, action: torch.Tensor) -> torch.Tensor:
        if self.discrete:
            idx = action.long() - self._act_start
            if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= self.act_dim):
                raise ValueError(f"batch['action'] holds values outside {self.act_space}")
            return F.one_hot(idx, self.act_dim).float()
        action = action.float()
        if action.shape[-1] != self.act_dim:
            raise ValueError(f"batch['action'] last dim {action.shape[-1]} != {self.act_dim}")
        if self._bounded:
            action = 2.0 * (action - self._low) / (self._high - self._low) - 1.0
        return action

    def _tensor(self, x: Any) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x), device=self.device)

    # ------------------------------------------------------------------ acting
    def initial_state(self, batch_size: int) -> State:
        """Zero latent state and previous action for ``batch_size`` environments."""
        c = self.cfg
        z = lambda *s: torch.zeros(*s, device=self.device)  # noqa: E731
        return {"deter": z(batch_size, c.deter), "stoch": z(batch_size, c.stoch * c.classes),
                "action": z(batch_size, self.act_dim)}

    @torch.inference_mode()
    def policy(self, obs: dict[str, np.ndarray], state: State | None, is_first: np.ndarray,
               greedy: bool = False) -> tuple[np.ndarray, State]:
        """One batched step: filter the latent state with ``obs`` and choose actions.

        ``obs[key]`` has a leading env axis B; ``is_first`` (B,) resets those envs' latent
        state. Returns actions (int64 (B,) or float32 (B, n) within the Box) and the state.
        """
        first = self._tensor(is_first).bool().reshape(-1)
        if state is None:
            state = self.initial_state(first.shape[0])
        keep = (~first).float().unsqueeze(-1)
        rssm = self.wm.rssm
        with self._autocast():
            embed = self.wm.encoder({k: self._tensor(obs[k]) for k in self.enc_keys})
            deter = rssm.core(state["deter"] * keep, state["stoch"] * keep,
                              rssm.action_in(state["action"] * keep))
            stoch = rssm.sample(rssm.post_logp(deter, rssm.embed_in(embed)))
            action = self.actor.sample(self.actor.dist(self.wm.feat(deter, stoch)), greedy)
        action = action.float()
        if not torch.isfinite(action).all():
            raise RuntimeError("the policy produced a non-finite action (diverged weights?)")
        return self._to_env(action), {"deter": deter.float(), "stoch": stoch.float(),
                                      "action": action}

    # ------------------------------------------------------------------ training
    def _prep(self, batch: dict[str, np.ndarray]) -> dict[str, Any]:
        missing = [k for k in self.obs_keys + ["action", "reward", "is_first", "is_terminal"]
                   if k not in batch]
        if missing:
            raise KeyError(f"training batch lacks {missing} (has {sorted(batch)})")
        reward = self._tensor(batch["reward"]).float()
        if reward.dim() != 2:
            raise ValueError(f"batch['reward'] must be (B, T), got {tuple(reward.shape)}")
        return {
            "obs": {k: self._tensor(batch[k]) for k in self.obs_keys},
            "action": self._to_model(self._tensor(batch["action"])),
            "reward": reward,
            "is_first": self._tensor(batch["is_first"]).bool(),
            "is_terminal": self._tensor(batch["is_terminal"]).bool(),
        }

    def _imagine_step(self, deter: torch.Tensor, stoch: torch.Tensor, act: torch.Tensor,
                      hot: OneHot | None = None
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One imagined step after ``act``: (deter, stoch, feat). ``hot``: the one-hot map
        of ``stoch`` (:mod:`.onehot`)."""
        rssm = self.wm.rssm
        deter, stoch = rssm.img_step(deter, stoch, rssm.action_in(act), hot)
        return deter, stoch, self.wm.feat(deter, stoch)

    def _rollout_step(self, deter: torch.Tensor, stoch: torch.Tensor, feat: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Sample an action at ``feat`` and imagine its step: (deter, stoch, feat, action)."""
        hot = self.wm.onehot(feat)
        act = self.actor.sample(self.actor.dist(feat, hot))
        return *self._imagine_step(deter, stoch, act, None if hot is None else hot.tail()), act

    def _imagine(self, deter: torch.Tensor, stoch: torch.Tensor, term: torch.Tensor
                 ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor],
                            dict[str, torch.Tensor]]:
        """Actor and critic losses from imagined rollouts starting at every posterior.

        Also returns what the replay value needs at the start states, which are the
        replay's own states: the imagined return (its bootstrap), the critic's logits (with
        their graph) and the slow critic's value, so the critics run once on those states.
        """
        cfg, wm, actor, critic = self.cfg, self.wm, self.actor, self.critic
        backprop = cfg.backprop_dynamics and not self.discrete
        feats = [wm.feat(deter, stoch)]
        acts = []
        if backprop:
            # gradients flow through the (frozen) model into the actions, so every step
            # keeps its graph and its policy evaluation
            params = []
            with frozen(wm):
                for _ in range(cfg.imag_horizon):
                    params.append(actor.dist(feats[-1]))
                    act = actor.sample(params[-1])
                    deter, stoch, feat = self._imagine_step(deter, stoch, act)
                    feats.append(feat)
                    acts.append(act)
        else:
            # REINFORCE needs no graph through the rollout: it runs without one (compiled
            # where large, kernels.StaticCompiled) and the policy is evaluated again with
            # gradients on the whole trajectory at once, as the reference does
            with torch.no_grad():
                for _ in range(cfg.imag_horizon):
                    deter, stoch, feat, act = self._rollout(deter, stoch, feats[-1])
                    feats.append(feat)
                    acts.append(act)
        feat = torch.stack(feats, 1)
        act = torch.stack(acts, 1)
        hot = wm.onehot(feat)  # heads skip the zeros of the one-hot stoch where that pays
        hot_t, hot_next = (None, None) if hot is None else (
            hot.rows(feat.shape[:2], slice(None, -1)), hot.rows(feat.shape[:2], slice(1, None)))
        if backprop:
            dist = tuple(torch.stack(x, 1) if x[0] is not None else None
                         for x in zip(*params, strict=True))
        else:
            dist = actor.dist(feat[:, :-1], hot_t)
        logp, ent = actor.logp_entropy(dist, act.detach())

        grad_ctx = (lambda: frozen(wm)) if backprop else torch.no_grad
        with grad_ctx():
            # reward and continuation of the imagined steps only: the start state's are
            # the replay's (its reward is not used, its continuation is the batch's)
            nxt = feat[:, 1:]
            rew = F.pad(twohot_mean(wm.reward(nxt, hot_next), wm.bins), (1, 0))
            con = torch.sigmoid(wm.cont(nxt, hot_next).squeeze(-1).float())
            con = torch.cat([(~term).float().unsqueeze(1), con], 1)
            live = con * cfg.gamma  # discount folded into the continue probability
            slow = critic.mean(torch.func.functional_call(
                critic, self.slow_critic, (feat.detach(),), {"onehot": hot}))
        # the critic on every imagined step: its loss on all but the last, and (without
        # slow_target) the bootstrap and baseline of the returns, detached
        logits = critic(feat.detach(), hot)
        with grad_ctx():
            target = slow if cfg.slow_target else critic.mean(logits.detach())
            ret = lambda_return(rew, live, target, cfg.return_lambda)
            weight = (torch.cumprod(live, 1) / cfg.gamma).detach()
        self.retnorm.update(ret)
        _, scale = self.retnorm.stats()
        adv = (ret - target[:, :-1]) / scale
        w = weight[:, :-1]
        if backprop:
            policy = -(w * (adv + cfg.entropy * ent)).mean()
        else:
            policy = -(w * (logp * adv.detach() + cfg.entropy * ent)).mean()
        logits = logits[:, :-1]
        ret_sg, slow_sg = ret.detach(), slow[:, :-1].detach()
        value = (w * twohot_loss(logits, ret_sg, critic.bins, slow_sg, cfg.slow_reg)).mean()
        metrics = {"imag_ret": ret_sg.mean(), "ret_scale": scale, "adv": adv.detach().mean(),
                   "actor_ent": ent.detach().mean(), "imag_rew": rew[:, 1:].detach().mean(),
                   "value": slow.mean()}
        if self.discrete:
            # the entropy of the policy averaged over the imagined states: near actor_ent,
            # the policy picks the same action everywhere (a collapse, not a plan)
            marginal = dist[0].detach().exp().flatten(0, -2).mean(0)
            metrics["actor_marginal_ent"] = -(marginal * marginal.clamp_min(1e-12).log()).sum()
        start = {"ret": ret_sg[:, 0], "logits": logits[:, 0], "slow": slow_sg[:, 0]}
        return {"policy": policy, "value": value}, metrics, start

    def _replay_value(self, data: dict[str, Any], start: dict[str, torch.Tensor]
                      ) -> torch.Tensor:
        """Critic loss on replayed trajectories, bootstrapped with the imagined returns.

        ``start``: the critics at the replay's states, from :meth:`_imagine`."""
        cfg, critic = self.cfg, self.critic
        b, t = data["reward"].shape
        with torch.no_grad():
            first = data["is_first"]
            # obs t is the last of its segment when obs t+1 starts a new episode
            last = torch.cat([first[:, 1:], torch.zeros_like(first[:, :1])], 1).float()
            live = (~data["is_terminal"]).float() * cfg.gamma
            ret = lambda_return(data["reward"], live, start["ret"].view(b, t),
                                cfg.return_lambda, last)
        logits = start["logits"].view(b, t, -1)[:, :-1]
        slow = start["slow"].view(b, t)[:, :-1]
        w = 1.0 - last[:, :-1]
        loss = twohot_loss(logits, ret, critic.bins, slow, cfg.slow_reg)
        return (w * loss).mean()

    def _update(self, data: dict[str, Any]) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        with self._autocast():
            losses, deters, stochs, metrics = self.wm.loss(
                data["obs"], data["action"], data["reward"], data["is_first"],
                data["is_terminal"])
            if self.step >= cfg.wm_head_start:
                ac_losses, ac_metrics, start = self._imagine(
                    deters.detach().flatten(0, 1), stochs.detach().flatten(0, 1),
                    data["is_terminal"].flatten())
                losses.update(ac_losses)
                metrics.update(ac_metrics)
                losses["repval"] = self._replay_value(data, start)
        total = sum(cfg.loss_scales[k] * v for k, v in losses.items())
        vals = torch.stack([v.detach().float() for v in losses.values()])
        if not bool(torch.isfinite(vals).all()):
            bad = [k for k, v in zip(losses, vals.tolist(), strict=False) if not np.isfinite(v)]
            raise RuntimeError(f"non-finite loss(es) {bad} at update {self.step}: "
                               f"{dict(zip(losses, vals.tolist(), strict=False))}")
        for opt in self.opts.values():
            opt.zero_grad(set_to_none=True)
        if self._scaler is not None:
            self._scaler.scale(total).backward()
            for opt in self.opts.values():
                self._scaler.unscale_(opt)
        else:
            total.backward()
        if cfg.optimizer == "adam":
            for name, opt in self.opts.items():
                clip = cfg.wm_clip if name == "wm" else cfg.ac_clip
                nn.utils.clip_grad_norm_(opt.param_groups[0]["params"], clip)
        for opt in self.opts.values():
            if self._scaler is not None:
                self._scaler.step(opt)
            else:
                opt.step()
        if self._scaler is not None:
            self._scaler.update()
        with torch.no_grad():
            slow = list(self.slow_critic.values())
            torch._foreach_lerp_(slow, [p.detach() for p in self.critic.parameters()],
                                 cfg.slow_critic_rate)
        self.step += 1
        metrics.update({f"loss/{k}": v.detach() for k, v in losses.items()})
        metrics["loss/total"] = total.detach()
        return metrics

    def train(self, batch: dict[str, np.ndarray]) -> dict[str, float]:
        """One update of world model, actor and critic on a (B, T) replay batch.

        Returns scalar metrics (losses under ``loss/<name>``). Raises ``RuntimeError`` naming
        the loss when a loss is non-finite.
        """
        metrics = self._update(self._prep(batch))
        keys = list(metrics)
        vals = torch.stack([metrics[k].float().reshape(()) for k in keys]).tolist()
        out = dict(zip(keys, vals, strict=False))
        out["updates"] = float(self.step)
        return out

    @torch.no_grad()
    def openloop(self, batch: dict[str, np.ndarray], context: int) -> dict[str, torch.Tensor]:
        """Filter ``context`` steps, then predict the rest open-loop from the given actions.

        Returns ``reward`` (B, T-context) and decoded observations for the predicted steps
        (images float in [0, 1]). Used for diagnostics and the world-model test.
        """
        data = self._prep(batch)
        wm, rssm = self.wm, self.wm.rssm
        obs = {k: v[:, :context] for k, v in data["obs"].items()}
        b = data["reward"].shape[0]
        embed = wm.encoder({k: v.flatten(0, 1) for k, v in obs.items() if k in self.enc_keys})
        act = data["action"] * (~data["is_first"]).float().unsqueeze(-1)
        act_in = rssm.action_in(act)
        deters, stochs, _ = rssm.observe(
            rssm.embed_in(embed).view(b, context, -1), act_in[:, :context],
            data["is_first"][:, :context], embed.new_zeros(b, self.cfg.deter),
            embed.new_zeros(b, self.cfg.stoch * self.cfg.classes))
        deter, stoch = deters[:, -1], stochs[:, -1]
        feats = []
        for t in range(context, data["reward"].shape[1]):
            deter, stoch = rssm.img_step(deter, stoch, act_in[:, t])
            feats.append(wm.feat(deter, stoch))
        feat = torch.stack(feats, 1).flatten(0, 1)
        out = {k: v.view(b, -1, *v.shape[1:]) for k, v in wm.decoder.predict(feat).items()}
        out["reward"] = twohot_mean(wm.reward(feat), wm.bins).view(b, -1)
        return out

    # ------------------------------------------------------------------ state
    def num_params(self) -> dict[str, int]:
        """Trainable parameter counts per component and in total."""
        count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
        wm = self.wm
        out = {"encoder": count(wm.encoder), "rssm": count(wm.rssm),
               "decoder": count(wm.decoder), "reward": count(wm.reward),
               "cont": count(wm.cont), "world_model": count(wm),
               "actor": count(self.actor), "critic": count(self.critic)}
        out["total"] = out["world_model"] + out["actor"] + out["critic"]
        return out

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume: weights, slow critic, optimisers, normaliser, step."""
        sd = {
            "version": 1,
            "config": self.cfg.to_dict(),
            "nets": self.nets.state_dict(),
            "slow_critic": {k: v.clone() for k, v in self.slow_critic.items()},
            "opts": {k: o.state_dict() for k, o in self.opts.items()},
            "step": self.step,
        }
        if self._scaler is not None:
            sd["scaler"] = self._scaler.state_dict()
        return sd

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict`; raises ValueError if the model shapes differ."""
        missing = {"nets", "slow_critic", "opts", "step"} - set(sd)
        if missing:
            raise ValueError(f"not an agent checkpoint: missing {sorted(missing)}")
        try:
            self.nets.load_state_dict(sd["nets"])
        except RuntimeError as err:
            raise ValueError(
                f"checkpoint does not fit this agent (preset {sd.get('config', {}).get('preset')}"
                f" vs {self.cfg.preset}, or different spaces): {err}") from err
        for k, v in sd["slow_critic"].items():
            self.slow_critic[k].copy_(v)
        if set(sd["opts"]) != set(self.opts):
            raise ValueError(f"checkpoint optimisers {sorted(sd['opts'])} != {sorted(self.opts)}")
        for k, o in self.opts.items():
            o.load_state_dict(sd["opts"][k])
        if self._scaler is not None and "scaler" in sd:
            self._scaler.load_state_dict(sd["scaler"])
        self.step = int(sd["step"])
