"""Agent configuration and model-size presets.

Sizes follow the current DreamerV3 code (``size1m`` ... ``size50m``; ``size12m``,
``size25m`` and ``size50m`` are aliases of ``small``, ``medium`` and ``large``), plus the
CPU default ``tiny`` and the lab's 2023 ``large`` (``lab``). Parameter counts below are for
the world model + actor + critic on a ``{image: 64x64x3}`` observation with a 4-way discrete
action (``Agent.num_params()['total']``, measured; the slow critic is a buffer, not counted).

========  =====  ======  =====  =====  =======  ==========  =========================
preset    deter  hidden  units  depth  classes  params      notes
========  =====  ======  =====  =====  =======  ==========  =========================
size1m    512    64      64     4      4        768,606     current code ``size1m``
tiny      512    128     128    16     16       2,812,518   CPU default; MLPs 2 layers
small     2048   256     256    16     16       11,834,214  current code ``size12m``
medium    3072   384     384    24     24       26,512,406  current code ``size25m``
large     4096   512     512    32     32       47,031,494  current code ``size50m``
lab       2048   768     768    64     32       47,495,558  2023 "large" dims, 4 layers
========  =====  ======  =====  =====  =======  ==========  =========================

(world model / actor / critic for tiny: 2,483,683 / 148,228 / 180,607. ``tiny`` is wider
than ``size1m`` (16x16 latents against 32x4, CNN depth 16 against 4): the default run and
the learning tests were tuned on it; 1.05M of its weights are the decoder's input layer,
1024-d latent to a 4x4x64 map, and its vector-only model has 1.5M. The ``lab`` preset keeps
the 2023 paper's large sizes but the current recipe; add ``v1=True`` for the 2023 choices.)

(``benchmarks/agent_speed.py`` records the counts with its timings.)

``tiny`` is meant for CPU (2 cores): its default train batch is 16 x 32
(``batch_size``/``batch_length``; the trainer reads them, the agent accepts any shape).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

#: the 2023 paper ("v1") choices where they differ from the current recipe
V1_OVERRIDES: dict[str, Any] = {
    "gru": "layernorm",
    "optimizer": "adam",
    "loss_scales": {"dyn": 0.5, "rep": 0.1},
}


def _default_scales() -> dict[str, float]:
    return {
        "rec": 1.0,
        "rew": 1.0,
        "con": 1.0,
        "dyn": 1.0,
        "rep": 0.1,
        "policy": 1.0,
        "value": 1.0,
        "repval": 0.3,
    }


@dataclass
class AgentConfig:
    """All DreamerV3 hyper-parameters (defaults: the current recipe, size ``tiny``).

    Batch convention for :meth:`Agent.train`: ``batch["action"][:, t]`` is the action that
    *produced* obs ``t`` (zero where ``is_first``); ``batch["reward"][:, t]`` is the reward
    that came with obs ``t``; ``is_terminal[:, t]`` says obs ``t`` is terminal.
    """

    # --- observation routing: None = automatic (images -> CNN, float vectors -> MLP)
    encoder_keys: tuple[str, ...] | None = None
    decoder_keys: tuple[str, ...] | None = None
    # --- sizes
    deter: int = 512
    hidden: int = 128  # RSSM hidden width
    stoch: int = 32
    classes: int = 16
    blocks: int = 8  # block-GRU groups (deter must divide)
    units: int = 128  # MLP width (encoder/decoder MLPs, heads)
    mlp_layers: int = 2  # encoder/decoder MLP, actor, critic depth
    head_layers: int = 1  # reward / continue heads (current code: 1)
    cnn_depth: int = 16
    cnn_mults: tuple[int, ...] = (2, 3, 4, 4)
    cnn_kernel: int = 4
    bins: int = 255
    # How float-vector observations are scaled. "bounds" (default): each dimension is
    # mapped to [-1, 1] by its space's bounds (symlog where a bound is infinite) for the
    # encoder, and decoded as a two-hot over ``bins`` in that range, so the loss counts
    # bins, not units: a position in [0, 1] and the same position in pixels cost the same.
    # "symlog": the reference's symlog inputs and symlog MSE, whose loss shrinks with the
    # values (positions in [0, 1] needed loss_scales.rec=100).
    vector_scale: str = "bounds"
    gru: str = "block"  # "block" (block GRU + RMSNorm) or "layernorm" (v1)
    norm: str = "rms"  # "rms" or "layer" for all MLP/CNN norms
    unimix: float = 0.01
    # --- world-model losses
    kl_free: float = 1.0
    loss_scales: dict[str, float] = field(default_factory=_default_scales)
    # --- behaviour
    imag_horizon: int = 15
    horizon: int = 333  # discount horizon: gamma = 1 - 1/horizon
    return_lambda: float = 0.95
    entropy: float = 3e-4
    actor_minstd: float = 0.1
    actor_maxstd: float = 1.0
    slow_critic_rate: float = 0.02
    slow_reg: float = 1.0
    # the imagined returns' bootstrap and the actor's baseline: the critic (the reference's
    # imag_loss slowtar=False) or its slow EMA copy (True)
    slow_target: bool = True
    # updates that train the world model alone before the actor and critic start, so they
    # do not optimise a model that does not yet know the state (README, "Learning"); 0: none
    wm_head_start: int = 0
    retnorm_decay: float = 0.99
    retnorm_limit: float = 1.0
    retnorm_perc: tuple[float, float] = (5.0, 95.0)
    # continuous actions: the actor's gradient goes back through the frozen model (as the
    # 2023 paper and sheeprl do); REINFORCE (False) did not learn Pendulum-v1 in 10k steps
    backprop_dynamics: bool = True
    # --- optimisation
    optimizer: str = "laprop"  # "laprop" (one optimiser) or "adam" (v1: per-module)
    lr: float = 4e-5
    ac_lr: float | None = None  # LaProp: actor and critic rate when it differs from lr
    policy_lr: float | None = None  # LaProp: the actor's rate when it differs from ac_lr
    eps: float = 1e-20
    beta1: float = 0.9
    beta2: float = 0.999
    agc: float = 0.3
    warmup: int = 1000
    # v1 Adam per-module settings
    wm_lr: float = 1e-4
    actor_lr: float = 3e-5
    critic_lr: float = 3e-5
    adam_eps: float = 1e-8
    wm_clip: float = 1000.0
    ac_clip: float = 100.0
    # --- run-time
    compile: bool = False  # torch.compile the update (CUDA mostly; CPU needs a C++ compiler)
    amp: str | None = None  # "bf16" autocast (CUDA, or CPUs with native bf16) | "fp16" (CUDA)
    cpu_keep_memory: bool = True  # glibc keeps freed blocks for reuse (runtime.py says why)
    fused_norm: bool = True  # compiled kernels (norm, image loss, imagination step; kernels.py)
    channels_last: bool = True
    batch_size: int = 16  # suggested replay batch for this preset (used by the trainer)
    batch_length: int = 32
    v1: bool = False
    preset: str = "tiny"

    @property
    def gamma(self) -> float:
        """Discount factor 1 - 1/horizon."""
        return 1.0 - 1.0 / self.horizon

    @classmethod
    def from_preset(cls, name: str = "tiny", **overrides: Any) -> AgentConfig:
        """Build a config from a named preset plus keyword overrides.

        ``v1=True`` applies the 2023 paper choices (LayerNorm GRU, dyn KL 0.5, Adam with
        per-module learning rates) before the other overrides.
        """
        name = ALIASES.get(name, name)
        if name not in PRESETS:
            raise ValueError(f"unknown agent preset {name!r}; choose one of "
                             f"{sorted(PRESETS) + sorted(ALIASES)}")
        values: dict[str, Any] = {"preset": name, **PRESETS[name]}
        if overrides.get("v1"):
            for key, val in V1_OVERRIDES.items():
                if key == "loss_scales":
                    values["loss_scales"] = {**_default_scales(), **val}
                else:
                    values[key] = val
        names = {f.name for f in dataclasses.fields(cls)}
        for key, val in overrides.items():
            if key not in names:
                raise ValueError(f"unknown agent config key {key!r}")
            if key == "loss_scales":
                val = {**values.get("loss_scales", _default_scales()), **val}
            values[key] = val
        return cls(**values)

    @classmethod
    def from_saved(cls, data: dict[str, Any]) -> AgentConfig:
        """The config a run folder's config.yaml wrote (``to_dict``), including runs from
        before a setting existed: those get the behaviour they were trained with."""
        return cls(**{"vector_scale": "symlog", **data})

    def __post_init__(self) -> None:
        if self.gru == "block" and self.deter % self.blocks:
            raise ValueError(f"deter={self.deter} must be divisible by blocks={self.blocks}")
        if self.gru not in ("block", "layernorm"):
            raise ValueError(f"gru must be 'block' or 'layernorm', not {self.gru!r}")
        if self.vector_scale not in ("bounds", "symlog"):
            raise ValueError(f"vector_scale must be 'bounds' or 'symlog', not "
                             f"{self.vector_scale!r}")
        if self.optimizer not in ("laprop", "adam"):
            raise ValueError(f"optimizer must be 'laprop' or 'adam', not {self.optimizer!r}")
        if not (isinstance(self.wm_head_start, int) and self.wm_head_start >= 0):
            raise ValueError(f"wm_head_start={self.wm_head_start!r} must be a whole number "
                             "of updates >= 0 (e.g. 500; 0: no head start)")
        for key in ("lr", "ac_lr", "policy_lr"):  # 0 holds those nets still (tests do)
            rate = getattr(self, key)
            if rate is not None and not rate >= 0:
                raise ValueError(f"{key}={rate} must be >= 0 (a learning rate; e.g. 1e-3)")
        unknown = set(self.loss_scales) - set(_default_scales())
        if unknown:
            raise ValueError(f"unknown loss scale(s) {sorted(unknown)}")
        self.loss_scales = {**_default_scales(), **self.loss_scales}
        for key in ("encoder_keys", "decoder_keys", "cnn_mults", "retnorm_perc"):
            val = getattr(self, key)
            if val is not None and not isinstance(val, tuple):
                setattr(self, key, tuple(val))

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict view (for YAML/JSON run configs)."""
        return dataclasses.asdict(self)


PRESETS: dict[str, dict[str, Any]] = {
    "size1m": dict(deter=512, hidden=64, units=64, cnn_depth=4, classes=4, blocks=8,
                   mlp_layers=3, batch_size=16, batch_length=64),
    "tiny": dict(deter=512, hidden=128, units=128, cnn_depth=16, classes=16, blocks=8,
                 mlp_layers=2, batch_size=16, batch_length=32),
    "small": dict(deter=2048, hidden=256, units=256, cnn_depth=16, classes=16, blocks=8,
                  mlp_layers=3, batch_size=16, batch_length=64),
    "medium": dict(deter=3072, hidden=384, units=384, cnn_depth=24, classes=24, blocks=8,
                   mlp_layers=3, batch_size=16, batch_length=64),
    "large": dict(deter=4096, hidden=512, units=512, cnn_depth=32, classes=32, blocks=8,
                  mlp_layers=3, batch_size=16, batch_length=64),
    "lab": dict(deter=2048, hidden=768, units=768, cnn_depth=64, classes=32, blocks=8,
                mlp_layers=4, batch_size=16, batch_length=64),
}

#: the current code's size names for the presets that follow it
ALIASES: dict[str, str] = {"size12m": "small", "size25m": "medium", "size50m": "large"}
