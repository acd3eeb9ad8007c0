"""World model: multi-key encoder/decoder, RSSM (block GRU), reward and continue heads."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .kernels import image_mse
from .loopgrad import deferred_weight_grads
from .nets import (
    MLP,
    BlockLinear,
    ConvDecoder,
    ConvEncoder,
    Dense,
    Linear,
    Norm,
    categorical_kl,
    free_bits,
    init_linear_,
    sample_onehot,
    symexp,
    symlog,
    twohot_bins,
    twohot_cross_entropy,
    twohot_encode,
    twohot_loss,
    unimix_logits,
    unimix_probs,
)
from .onehot import MIN_CLASSES, OneHot
from .onehot import pays as onehot_pays
from .presets import AgentConfig
from .runtime import autocast_dtype


def split_obs_keys(obs_space: gym.spaces.Dict) -> tuple[list[str], list[str]]:
    """Image keys (uint8 HxWxC) and vector keys (1-d float) of a Dict space, sorted.

    Anything else (integer scalars, text, nested spaces) is ignored by the agent.
    """
    images, vectors = [], []
    for key, space in obs_space.spaces.items():
        if not isinstance(space, gym.spaces.Box):
            continue
        if len(space.shape) == 3 and space.dtype == np.uint8:
            images.append(key)
        elif len(space.shape) == 1 and np.issubdtype(space.dtype, np.floating):
            vectors.append(key)
    return sorted(images), sorted(vectors)


def _route(obs_space: gym.spaces.Dict, keys: tuple[str, ...] | None, what: str
           ) -> tuple[list[str], list[str]]:
    images, vectors = split_obs_keys(obs_space)
    if keys is None:
        return images, vectors
    for key in keys:
        if key not in images and key not in vectors:
            raise ValueError(
                f"{what} key {key!r} is not a uint8 HxWxC image or a 1-d float vector in the "
                f"observation space (usable keys: {images + vectors})")
    return [k for k in images if k in keys], [k for k in vectors if k in keys]


#: a finite bound beyond this is treated as no bound (spaces often say +-3.4e38 for "any")
MAX_BOUND = 1e6
#: the symlog range that the two-hot bins of an unbounded vector dimension cover
SYMLOG_LIMIT = 20.0


class VectorScale(nn.Module):
    """Maps the vector keys' values to the model's units and back (``vector_scale``).

    ``"bounds"``: a dimension with finite bounds goes to [-1, 1] by them; one without goes
    through symlog (the reference's input transform, as for rewards). ``"symlog"``: every
    dimension through symlog. :meth:`to_bins` further divides symlog dimensions by
    :data:`SYMLOG_LIMIT`, so that one set of two-hot bins on [-1, 1] serves all dimensions.
    """

    def __init__(self, spaces: list[gym.spaces.Box], mode: str) -> None:
        super().__init__()
        low = np.concatenate([np.asarray(s.low, np.float64).ravel() for s in spaces])
        high = np.concatenate([np.asarray(s.high, np.float64).ravel() for s in spaces])
        bounded = (np.isfinite(low) & np.isfinite(high) & (np.abs(low) < MAX_BOUND)
                   & (np.abs(high) < MAX_BOUND) & (mode == "bounds"))
        span = np.where(bounded & (high > low), high - low, 1.0)
        self.register_buffer("low", torch.as_tensor(np.where(bounded, low, 0.0),
                                                    dtype=torch.float32), persistent=False)
        self.register_buffer("span", torch.as_tensor(span, dtype=torch.float32),
                             persistent=False)
        self.register_buffer("bounded", torch.as_tensor(bounded), persistent=False)
        limit = np.where(bounded, 1.0, SYMLOG_LIMIT)
        self.register_buffer("limit", torch.as_tensor(limit, dtype=torch.float32),
                             persistent=False)

    def forward(self, vec: torch.Tensor) -> torch.Tensor:
        """Raw values (..., D) -> model units: [-1, 1] where bounded, symlog elsewhere."""
        scaled = 2.0 * (vec - self.low) / self.span - 1.0
        return torch.where(self.bounded, scaled, symlog(vec))

    def inverse(self, unit: torch.Tensor) -> torch.Tensor:
        """Model units -> raw values (the inverse of :meth:`forward`)."""
        return torch.where(self.bounded, self.low + (unit + 1.0) * 0.5 * self.span,
                           symexp(unit))

    def to_bins(self, vec: torch.Tensor) -> torch.Tensor:
        """Raw values -> the two-hot range [-1, 1] (clamped there by the encoding)."""
        return self(vec) / self.limit

    def from_bins(self, z: torch.Tensor) -> torch.Tensor:
        """Two-hot range -> raw values."""
        return self.inverse(z * self.limit)


class MultiEncoder(nn.Module):
    """CNN over the (channel-concatenated) images + MLP over the scaled vectors."""

    def __init__(self, obs_space: gym.spaces.Dict, cfg: AgentConfig) -> None:
        super().__init__()
        self.img_keys, self.vec_keys = _route(obs_space, cfg.encoder_keys, "encoder")
        if not self.img_keys and not self.vec_keys:
            raise ValueError("the agent found no image or float-vector observation to encode")
        self.out_dim = 0
        self.cnn = self.mlp = None
        if self.img_keys:
            shapes = [obs_space[k].shape for k in self.img_keys]
            if len({s[:2] for s in shapes}) != 1 or shapes[0][0] != shapes[0][1]:
                raise ValueError(f"image observations must be square and equal-sized: {shapes}")
            chans = sum(s[2] for s in shapes)
            self.cnn = ConvEncoder(chans, shapes[0][0], cfg.cnn_depth, cfg.cnn_mults,
                                   cfg.cnn_kernel, cfg.norm)
            self.out_dim += self.cnn.out_dim
        if self.vec_keys:
            dim = sum(obs_space[k].shape[0] for k in self.vec_keys)
            self.scale = VectorScale([obs_space[k] for k in self.vec_keys], cfg.vector_scale)
            self.mlp = MLP(dim, cfg.units, cfg.mlp_layers, norm=cfg.norm)
            self.out_dim += cfg.units

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """obs[key]: (N, ...) -> (N, out_dim)."""
        outs = []
        if self.cnn is not None:
            imgs = [obs[k] for k in self.img_keys]
            img = imgs[0] if len(imgs) == 1 else torch.cat(imgs, -1)
            outs.append(self.cnn(img))
        if self.mlp is not None:
            vec = torch.cat([obs[k].float() for k in self.vec_keys], -1)
            outs.append(self.mlp(self.scale(vec)))
        return outs[0] if len(outs) == 1 else torch.cat(outs, -1)


class MultiDecoder(nn.Module):
    """Reconstructs images (MSE in [-0.5, 0.5] pixel units) and vectors.

    Vectors: with ``vector_scale="bounds"`` a two-hot cross-entropy per dimension over
    ``cfg.bins`` bins on its scaled range (:class:`VectorScale`), so a one-bin error costs
    the same whatever the key's units; with ``"symlog"``, the reference's symlog MSE.
    """

    def __init__(self, obs_space: gym.spaces.Dict, feat: int, cfg: AgentConfig) -> None:
        super().__init__()
        self.img_keys, self.vec_keys = _route(obs_space, cfg.decoder_keys, "decoder")
        self.cnn = self.mlp = None
        if self.img_keys:
            shapes = [obs_space[k].shape for k in self.img_keys]
            self.img_chans = [s[2] for s in shapes]
            self.cnn = ConvDecoder(feat, sum(self.img_chans), shapes[0][0], cfg.cnn_depth,
                                   cfg.cnn_mults, cfg.cnn_kernel, cfg.norm, cfg.channels_last)
        if self.vec_keys:
            self.vec_dims = [obs_space[k].shape[0] for k in self.vec_keys]
            self.twohot = cfg.vector_scale == "bounds"
            self.scale = VectorScale([obs_space[k] for k in self.vec_keys], cfg.vector_scale)
            per_dim = cfg.bins if self.twohot else 1
            self.mlp = MLP(feat, cfg.units, cfg.mlp_layers, out=sum(self.vec_dims) * per_dim,
                           norm=cfg.norm)
            self.register_buffer("bins", torch.linspace(-1.0, 1.0, cfg.bins),
                                 persistent=False)

    def loss(self, feat: torch.Tensor, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """Summed reconstruction loss per sample: feat (N, F) -> (N,)."""
        total = torch.zeros(feat.shape[0], device=feat.device)
        if self.cnn is not None:
            imgs = [obs[k] for k in self.img_keys]
            img = imgs[0] if len(imgs) == 1 else torch.cat(imgs, -1)
            total = total + image_mse(self.cnn(feat), img)
        if self.mlp is not None:
            pred = self.mlp(feat).float()
            vec = torch.cat([obs[k].float() for k in self.vec_keys], -1)
            if self.twohot:
                target = twohot_encode(self.scale.to_bins(vec), self.bins)
                total = total + twohot_cross_entropy(pred.view(*vec.shape, -1), target).sum(-1)
            else:
                total = total + (pred - self.scale(vec)).square().sum(-1)
        return total

    def predict(self, feat: torch.Tensor) -> dict[str, torch.Tensor]:
        """Decoded observations: images as float in [0, 1] (N, H, W, C), vectors raw."""
        out: dict[str, torch.Tensor] = {}
        if self.cnn is not None:
            img = (self.cnn(feat).float() + 0.5).clamp(0, 1)
            for key, part in zip(self.img_keys, img.split(self.img_chans, -1), strict=False):
                out[key] = part
        if self.mlp is not None:
            pred = self.mlp(feat).float()
            if self.twohot:
                probs = torch.softmax(pred.view(feat.shape[0], -1, self.bins.numel()), -1)
                vec = self.scale.from_bins(probs @ self.bins)
            else:
                vec = self.scale.inverse(pred)
            for key, part in zip(self.vec_keys, vec.split(self.vec_dims, -1), strict=False):
                out[key] = part
        return out


class RSSM(nn.Module):
    """Recurrent state-space model with a block GRU (or the v1 LayerNorm GRU).

    State: ``deter`` (N, D) and ``stoch`` (N, S*C), the flattened one-hot sample.
    ``h_t = f(h_{t-1}, z_{t-1}, a_{t-1})``; prior ``p(z_t | h_t)``; posterior
    ``q(z_t | h_t, x_t)``. Input projections that do not depend on the recurrence (actions,
    embeddings) are computed for all time steps at once outside the loop.
    """

    def __init__(self, cfg: AgentConfig, act_dim: int, embed_dim: int) -> None:
        super().__init__()
        self.cfg = cfg
        d, h, s, c, g = cfg.deter, cfg.hidden, cfg.stoch, cfg.classes, cfg.blocks
        self.deter, self.stoch_dim, self.blocks = d, s * c, g
        self.kind = cfg.gru
        if self.kind == "block":
            self.in_deter = Dense(d, h, cfg.norm)
            self.in_stoch = Dense(s * c, h, cfg.norm)
            self.in_act = Dense(act_dim, h, cfg.norm)
            # The reference feeds every block [its deter slice, shared inputs]; that equals a
            # dense map of the shared inputs plus a block-diagonal map of deter.
            self.hid_x = Linear(3 * h, d)
            init_linear_(self.hid_x.weight)
            nn.init.zeros_(self.hid_x.bias)
            self.hid_d = BlockLinear(d, d, g, bias=False)
            self.hid_norm = Norm(d, cfg.norm)
            self.gru = BlockLinear(d, 3 * d, g)
        else:
            self.in_stoch = Linear(s * c, h, bias=False)
            self.in_act = Linear(act_dim, h, bias=False)
            for lin in (self.in_stoch, self.in_act):
                init_linear_(lin.weight)
            self.in_norm = Norm(h, "layer")
            self.gru_x = Linear(h, 3 * d, bias=False)
            self.gru_d = Linear(d, 3 * d, bias=False)
            for lin in (self.gru_x, self.gru_d):
                init_linear_(lin.weight)
            self.gru_norm = Norm(3 * d, "layer")
        self.prior_net = MLP(d, h, 1, out=s * c, norm=cfg.norm)
        self.post_d = Linear(d, h, bias=False)
        self.post_e = Linear(embed_dim, h, bias=False)
        for lin in (self.post_d, self.post_e):
            init_linear_(lin.weight)
        self.post_norm = Norm(h, cfg.norm)
        self.post_out = Linear(h, s * c)
        init_linear_(self.post_out.weight)
        nn.init.zeros_(self.post_out.bias)

    # -- pieces
    def action_in(self, action: torch.Tensor) -> torch.Tensor:
        """Project (model-space) actions; batched over any leading dims."""
        if self.kind == "block":
            # the reference bounds action magnitudes to 1 without gradient
            action = action / torch.clamp(action.abs().detach(), min=1.0)
        return self.in_act(action)

    def embed_in(self, embed: torch.Tensor) -> torch.Tensor:
        """Embedding half of the posterior's first layer (batched outside the loop)."""
        return self.post_e(embed)

    def core(self, deter: torch.Tensor, stoch: torch.Tensor, act_in: torch.Tensor,
             hot: OneHot | None = None) -> torch.Tensor:
        """One deterministic step h_t = f(h_{t-1}, z_{t-1}, a_{t-1}); ``hot``: the one-hot
        map of ``stoch`` where known (:mod:`.onehot`)."""
        n = deter.shape[0]
        if self.kind == "block":
            x = torch.cat([self.in_deter(deter), self.in_stoch(stoch, hot), act_in], -1)
            x = self.hid_norm.silu(self.hid_x(x) + self.hid_d(deter))
            gates = self.gru(x).view(n, self.blocks, 3, -1)
            reset, cand, update = (gates[:, :, i].reshape(n, -1) for i in range(3))
        else:
            x = self.in_norm.silu(self.in_stoch(stoch, hot) + act_in)
            gates = self.gru_norm(self.gru_x(x) + self.gru_d(deter))
            reset, cand, update = gates.chunk(3, -1)
        reset = torch.sigmoid(reset)
        cand = torch.tanh(reset * cand)
        update = torch.sigmoid(update - 1.0)
        return update * cand + (1.0 - update) * deter

    def _prior_logits(self, deter: torch.Tensor) -> torch.Tensor:
        logits = self.prior_net(deter).float()
        return logits.view(*deter.shape[:-1], -1, self.cfg.classes)

    def prior_logp(self, deter: torch.Tensor) -> torch.Tensor:
        """Prior log-probs (..., S, C) with unimix."""
        return unimix_logits(self._prior_logits(deter), self.cfg.unimix)

    def post_logp(self, deter: torch.Tensor, emb_in: torch.Tensor) -> torch.Tensor:
        """Posterior log-probs (N, S, C) with unimix."""
        x = self.post_norm.silu(self.post_d(deter) + emb_in)
        logits = self.post_out(x).float()
        return unimix_logits(logits.view(deter.shape[0], -1, self.cfg.classes),
                             self.cfg.unimix)

    def sample(self, logp: torch.Tensor) -> torch.Tensor:
        """Straight-through one-hot sample from log-probs, flattened to (..., S*C)."""
        return sample_onehot(logp.exp()).flatten(-2)

    def loop_layers(self) -> list[nn.Module]:
        """The linear layers run once per step of :meth:`observe` (inputs projected
        outside the loop excluded)."""
        post = [self.post_d, self.post_out]
        if self.kind == "block":
            return [self.in_deter.linear, self.in_stoch.linear, self.hid_x, self.hid_d,
                    self.gru] + post
        return [self.in_stoch, self.gru_x, self.gru_d] + post

    # -- sequences
    def observe(self, emb_in: torch.Tensor, act_in: torch.Tensor, is_first: torch.Tensor,
                deter: torch.Tensor, stoch: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Filter a (B, T) sequence; returns deters (B,T,D), stochs (B,T,SC), post logp."""
        keep = (~is_first).to(deter.dtype).unsqueeze(-1).unbind(1)  # T x (B, 1)
        # unbind, not [:, t]: each indexed step's backward would add a full-size zero
        # gradient of the whole sequence
        emb_steps, act_steps = emb_in.unbind(1), act_in.unbind(1)
        deters, stochs, logps = [], [], []
        with deferred_weight_grads(self.loop_layers()):
            for k, act_t, emb_t in zip(keep, act_steps, emb_steps, strict=True):
                deter = self.core(deter * k, stoch * k, act_t)
                logp = self.post_logp(deter, emb_t)
                stoch = self.sample(logp)
                deters.append(deter)
                stochs.append(stoch)
                logps.append(logp)
        return torch.stack(deters, 1), torch.stack(stochs, 1), torch.stack(logps, 1)

    def img_step(self, deter: torch.Tensor, stoch: torch.Tensor, act_in: torch.Tensor,
                 hot: OneHot | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """One imagined step from the prior (``hot``: see :meth:`core`)."""
        deter = self.core(deter, stoch, act_in, hot)
        probs = unimix_probs(self._prior_logits(deter), self.cfg.unimix)
        return deter, sample_onehot(probs).flatten(-2)


class WorldModel(nn.Module):
    """Encoder, RSSM, decoder, reward (symexp two-hot) and continue (Bernoulli) heads."""

    def __init__(self, obs_space: gym.spaces.Dict, act_dim: int, cfg: AgentConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = MultiEncoder(obs_space, cfg)
        self.rssm = RSSM(cfg, act_dim, self.encoder.out_dim)
        self.feat_dim = cfg.deter + cfg.stoch * cfg.classes
        self.decoder = MultiDecoder(obs_space, self.feat_dim, cfg)
        self.reward = MLP(self.feat_dim, cfg.units, cfg.head_layers, out=cfg.bins,
                          norm=cfg.norm, outscale=0.0)  # zero init: predicts exactly 0
        self.cont = MLP(self.feat_dim, cfg.units, cfg.head_layers, out=1, norm=cfg.norm)
        self.register_buffer("bins", twohot_bins(cfg.bins), persistent=False)

    @staticmethod
    def feat(deter: torch.Tensor, stoch: torch.Tensor) -> torch.Tensor:
        """Model state features [h, z], in the autocast dtype when autocast is on.

        Every consumer is a linear layer that autocast would cast to; casting once here
        saves a cast per head (four heads read the 16k imagined states of an update).
        """
        dtype = autocast_dtype(deter.device.type)
        if dtype is not None:
            deter, stoch = deter.to(dtype), stoch.to(dtype)
        return torch.cat([deter, stoch], -1)

    def onehot(self, feat: torch.Tensor) -> OneHot | None:
        """Where the ones of ``feat``'s stoch part are, for heads that can skip its zeros
        (:mod:`.onehot`); None where that does not pay."""
        if self.cfg.classes < MIN_CLASSES or not onehot_pays(feat):
            return None
        return OneHot.of(feat, self.cfg.stoch, self.cfg.classes)

    def loss(self, obs: dict[str, torch.Tensor], action: torch.Tensor, reward: torch.Tensor,
             is_first: torch.Tensor, is_terminal: torch.Tensor
             ) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor,
                        dict[str, torch.Tensor]]:
        """World-model losses (each a scalar mean over B, T) and posterior states.

        Returns ``(losses, deters, stochs, metrics)`` with deters/stochs (B, T, ...).
        """
        cfg = self.cfg
        b, t = reward.shape
        flat = {k: v.flatten(0, 1) for k, v in obs.items()}
        embed = self.encoder(flat)
        emb_in = self.rssm.embed_in(embed).view(b, t, -1)
        action = action * (~is_first).to(action.dtype).unsqueeze(-1)
        act_in = self.rssm.action_in(action)
        zeros_d = embed.new_zeros(b, cfg.deter)
        zeros_s = embed.new_zeros(b, cfg.stoch * cfg.classes)
        deters, stochs, post = self.rssm.observe(emb_in, act_in, is_first, zeros_d, zeros_s)
        prior = self.rssm.prior_logp(deters)
        # KL balancing: dyn trains the prior towards the (fixed) posterior, rep the reverse
        dyn = categorical_kl(post.detach(), prior)
        rep = categorical_kl(post, prior.detach())
        feat = self.feat(deters, stochs).flatten(0, 1)
        rec = self.decoder.loss(feat, flat)
        rew = twohot_loss(self.reward(feat), reward.flatten(), self.bins)
        con_logit = self.cont(feat).squeeze(-1).float()
        con_target = (~is_terminal).flatten().float()
        con = F.binary_cross_entropy_with_logits(con_logit, con_target, reduction="none")
        losses = {
            "rec": rec.mean(),
            "rew": rew.mean(),
            "con": con.mean(),
            "dyn": free_bits(dyn, cfg.kl_free).mean(),
            "rep": free_bits(rep, cfg.kl_free).mean(),
        }
        metrics = {"kl": rep.detach().mean(),
                   "post_ent": -(post.exp() * post).sum((-1, -2)).detach().mean(),
                   "prior_ent": -(prior.exp() * prior).sum((-1, -2)).detach().mean()}
        return losses, deters, stochs, metrics
