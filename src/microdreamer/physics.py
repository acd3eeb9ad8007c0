"""Dynamics of an acoustically actuated microbubble swarm in a microfluidic chip.

Units: micrometres and seconds; positions are kept in mask pixels of the layout and
converted with ``um_per_px``. One :meth:`SwarmPhysics.step` is one camera frame.

Model (sources in ``PHYSICS.md`` of the project notes):

* PZT push. PZT *i* emits a travelling wave; the primary radiation force on a bubble is
  ``F ~ sigma_e(f) P^2 / (2 rho c^2)`` (a travelling wave pushes along its direction), with
  ``P ~ Vpp``. The extinction cross-section of a bubble of radius ``R0`` near resonance is
  ``sigma ~ 4 pi R0^2 / [((f0/f)^2 - 1)^2 + delta^2]`` (Ainslie & Leighton, JASA 126, 2163,
  2009), ``f0`` the Minnaert frequency ``f0 = 3.28 / R0[m]`` Hz for air in water. A cluster
  averages the response over a log-normal size distribution. The net effect of PZT *i* is a
  drift velocity ``gain[i] * V(Vpp) * S(f) / S(f_ref)``, where ``gain[i]`` is a
  2-vector per PZT fitted to the lab's bench logs (not an ideal unit vector: the real
  axes are anisotropic) and a persistent ``bias`` velocity (left/right PZTs also push +y on
  the bench) is added in proportion to the total drive factor, so it scales with power.
  Linear acoustics gives ``V = (Vpp / vpp_ref)^2``; on the lab's bench the push grows far
  more slowly between 10 and 14 V (saturation of the transducer and of the bubbles'
  oscillation, shielding inside a dense cluster), so above ``vpp_ref`` it is
  ``(Vpp / vpp_ref)^p`` with ``p = vpp_exponent`` fitted to the logs together with the
  size law below (:func:`vpp_factor`, ``calibration.fit_drive_law``).
* Size. For a single bubble layer the force grows with the projected area (R^2) and the
  Stokes drag with R (``6 pi mu R v``), so the drift speed would scale as
  ``(R / radius_ref)^q`` with ``q = 1`` (``size_exponent``). The lab's logs show no such
  growth once walls are accounted for (the logged blob looks larger in open channel and
  smaller where the swarm is squeezed against a wall), so ``q`` is fitted as well.
* Overdamped motion (particle Reynolds number << 1): velocity = force / drag, no inertia.
  Near a wall the mobility drops: Faxen's series for motion parallel to the wall and
  Brenner's result (in the Bevan & Prieve 2000 approximation) for motion normal to it.
* Random motion: heavy-tailed (Student-t) displacements per frame, fitted to the logs
  (acoustic streaming and bubble dynamics dominate; Brownian motion of a 15 um cluster is
  ~0.03 um per frame and negligible).
* Bursts: on the bench most of the drift arrives in single-frame jumps (stick-slip on the
  walls, bubble pulsation), not steadily. The acoustic push of each frame is multiplied by
  a random factor ``J ~ Gamma(k, 1/k)`` (mean 1; ``burst_shape`` k < 1 is bursty, 0
  disables it), so the mean drift is unchanged while its distribution is heavy-tailed.
* Latency: the bench responds to a command after ``latency_frames`` frames (camera,
  processing and switching delays), fitted to the logs.
* Walls, as in the paper's Algorithm 2: try the move; if it enters a wall retry at half
  amplitude; otherwise slide along the wall (the normal component removed) and count a
  collision, which shrinks the swarm. Clusters grow slowly by aggregation.
* Flow: a :class:`FlowField` derived from the geometry (potential flow between inlet and
  outlet, solved on the mask) shaped across the channel by the Poiseuille profile
  ``u = 1.5 U (1 - (2y/w)^2)``, zero at the walls; steady or pulsatile
  ``U(t) = U0 (1 + A sin(2 pi f_h t))`` (quasi-steady: Womersley ~0.8 on the lab's chips).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

import numpy as np
from scipy import ndimage as ndi
from scipy.sparse import coo_matrix
from scipy.sparse.linalg import spsolve

from .layouts import Layout, LayoutError

# Directions of the bench's eight PZTs in image axes (+y down), in the bench's order:
# 1 down, 2 right, 3 left, 4 up, 5 down-right, 6 down-left, 7 up-right, 8 up-left.
_S = math.sqrt(0.5)
BENCH_DIRECTIONS = np.array([[0, 1], [1, 0], [-1, 0], [0, -1],
                             [_S, _S], [-_S, _S], [_S, -_S], [-_S, -_S]], dtype=np.float64)
BENCH_DIRECTIONS_4 = BENCH_DIRECTIONS[:4]

# Scale of the lab's bench camera. Not logged; inferred from the tracked swarm: its blob
# area (median ~130 px) is a disk of radius ~6.5 px, and the swarms are ~15 um in radius
# (PHYSICS.md), so ~2 um per px; the vascular channels are then ~95 um wide.
BENCH_UM_PER_PX = 2.0

# Fitted by benchmarks/calibration.py (calibration.fit_shared with the drive-law search) to
# the lab's three bench sessions of 2024-04-24 (vascular chip at BENCH_UM_PER_PX, 33 fps),
# each with its own session factors: drift velocity per PZT (um/s) at the reference drive,
# and the common bias.
BENCH_GAIN_UM_S = np.array([[226.5, 1256.9], [513.3, -153.7], [-189.6, -106.1],
                            [153.4, -303.5], [292.8, 4.0], [-406.0, 837.1],
                            [243.9, -319.8], [-850.2, -1210.9]])
BENCH_BIAS_UM_S = np.array([-128.4, 164.3])


@dataclass
class PhysicsConfig:
    """Physical parameters; defaults are calibrated to the lab's bench (BENCH_UM_PER_PX).

    Every field is a plain number or tuple so that the config serialises to YAML.
    """

    fps: float = 33.0
    n_pzt: int = 8
    exclusive: bool = True            # one PZT driven at a time, as on the bench
    gain_um_s: tuple = tuple(map(tuple, BENCH_GAIN_UM_S))
    bias_um_s: tuple = tuple(BENCH_BIAS_UM_S)
    pzt_gain_jitter: float = 0.0      # relative random gain per PZT (domain randomisation)
    vpp_ref: float = 10.0
    vpp_exponent: float = 0.5         # push ~ (Vpp / vpp_ref)^this above vpp_ref (vpp_factor)
    vpp_range: tuple = (6.0, 14.0)
    freq_ref_hz: float = 2.5e6
    freq_range_hz: tuple = (2.1e6, 2.9e6)
    bubble_radius_um: float = 1.244   # median radius of the cluster's bubbles (f0 ~ 2.6 MHz)
    bubble_radius_spread: float = 0.25  # log-normal sigma of bubble radii
    damping: float = 0.2              # total damping constant delta
    radius_um: float = 15.0           # initial swarm radius
    radius_ref_um: float = 15.0       # radius at which gain applies
    size_exponent: float = 0.5        # drift ~ (radius / radius_ref)^this (fitted; 1: R^2 / R)
    radius_min_um: float = 6.0        # the episode ends below this (Algorithm 2)
    radius_max_um: float = 30.0
    shrink_on_collision: float = 0.97
    aggregation_rate: float = 0.01    # relative radius growth per second by aggregation
    noise_um: float = 0.2098          # scale of the per-frame Student-t random displacement
    noise_dof: float = 0.85           # degrees of freedom (heavy tail)
    noise_clip_um: float = 60.0       # no single frame jumps farther than this
    burst_shape: float = 0.7          # Gamma shape k of the per-frame push factor (0: steady)
    latency_frames: int = 5
    wall_mobility: bool = True
    contact_um: float = 1.0           # gap below which the swarm is on the wall
    flow_speed_um_s: float = 0.0      # mean flow speed U0 (0: no flow)
    flow_pulse_amplitude: float = 0.0  # A in U0 (1 + A sin(2 pi f_h t))
    flow_pulse_hz: float = 1.2        # heart-rate-like 60-100 bpm
    flow_coupling: float = 1.0        # fraction of the local flow speed the swarm takes

    def __post_init__(self) -> None:
        gain = np.asarray(self.gain_um_s, dtype=np.float64)
        if self.n_pzt not in (4, 8) and gain.shape[0] != self.n_pzt:
            raise ValueError(f"n_pzt={self.n_pzt}: give gain_um_s with {self.n_pzt} rows "
                             "(default layouts exist for 4 and 8 PZTs)")
        if self.n_pzt == 4 and gain.shape[0] == 8:
            # Four PZTs on the axes: keep the bench's four axis gains.
            self.gain_um_s = tuple(map(tuple, gain[:4]))
        for name in ("fps", "vpp_ref", "freq_ref_hz", "radius_um", "radius_min_um",
                     "bubble_radius_um", "damping"):
            if not getattr(self, name) > 0:
                raise ValueError(f"physics.{name} must be > 0, got {getattr(self, name)}")
        if self.latency_frames < 0:
            raise ValueError(f"physics.latency_frames must be >= 0, got {self.latency_frames}")
        if self.radius_min_um >= self.radius_um:
            raise ValueError(f"physics.radius_min_um ({self.radius_min_um}) must be below "
                             f"radius_um ({self.radius_um})")

    @classmethod
    def lab_sim(cls, **overrides) -> PhysicsConfig:
        """The lab's own kinematic simulator: ideal directions, fast, little noise.

        Reproduces its behaviour for comparison: each PZT moves the swarm along its ideal
        direction at 200 um/s, with no bias, bursts, latency or wall mobility drop.
        """
        n = overrides.get("n_pzt", 8)
        dirs = BENCH_DIRECTIONS if n == 8 else BENCH_DIRECTIONS_4
        base = dict(gain_um_s=tuple(map(tuple, dirs * 200.0)), bias_um_s=(0.0, 0.0),
                    noise_um=0.3, noise_dof=30.0, latency_frames=0, wall_mobility=False,
                    burst_shape=0.0,
                    aggregation_rate=0.0)
        base.update(overrides)
        return cls(**base)

    def with_updates(self, **changes) -> PhysicsConfig:
        """A copy with some fields changed (validated)."""
        known = {f.name for f in fields(self)}
        unknown = set(changes) - known
        if unknown:
            raise ValueError(f"unknown physics parameter(s) {sorted(unknown)}; known: "
                             f"{sorted(known)}")
        return replace(self, **changes)


@dataclass
class Randomization:
    """Domain randomisation, sampled per episode.

    Per-session factors (``microdreamer.calibration.SessionFactors``), each a range
    ``(low, high)`` drawn log-uniformly, ``(1, 1)`` disables it; they act as in
    :meth:`apply_factors`:

    * ``drive``: overall drive efficiency (every PZT's push and the bias);
    * ``resonance_scale``: scale of ``bubble_radius_um`` (where the bubbles resonate);
    * ``noise_scale``: scale of ``noise_um``;
    * ``pzt``: each PZT's efficiency, drawn independently per PZT;
    * ``burst``: scale of ``burst_shape`` (not fitted per session by default).

    Further relative spreads (0 disables each; uniform in ``1 +- spread``): ``gain`` (per
    PZT gain scale), ``gain_rotation_deg``, ``bias_um_s`` (absolute, um/s), ``resonance``
    (bubble radius), ``noise``, ``flow`` and ``radius`` (initial swarm radius).

    Derivation of :meth:`default`: the factors ``drive, resonance, noise, pzt``
    (``microdreamer.calibration.DEFAULT_FACTORS``) fitted on top of the default
    :class:`PhysicsConfig` to each of the lab's three bench sessions of 2024-04-24 (each
    CSV one session), once on the whole session and once on every 4th episode
    (``calibration.fit_session``; the same fits as ``factors_on_defaults`` in
    ``benchmarks/results/calibration.json``):

    ============ ============= ============= ============= ============ ==============
    factor        191451        203652        201505        extremes     default range
    ============ ============= ============= ============= ============ ==============
    drive         1.34 / 1.78   1.08 / 1.36   0.94 / 0.96   0.94-1.78    0.75-2.25
    resonance     0.93 / 0.77   1.17 / 1.17   0.93 / 0.77   0.77-1.17    0.6-1.5
    noise         0.84 / 0.84   0.84 / 0.84   0.42 / 0.84   0.42-0.84    0.33-1.05
    pzt (min-max) 0.61-2.14     0.54-1.85     0.45-1.50     0.45-2.14    0.35-2.7
    ============ ============= ============= ============= ============ ==============

    (whole session / every 4th episode; pzt: the extremes of both fits). Each range is the
    extremes widened by a factor 1.25 on both sides (a chosen 25% margin: three sessions
    are few, and a session's factors move by up to 35% between the two fits above;
    rounded outwards). The burst shape is not a session factor: fitting it lowered one
    session's errors and raised another's (``explain`` in the benchmark), so ``burst``
    stays (1, 1). The remaining spreads are not fitted to the logs: the gain rotation
    (15 deg) and the flow (30%) and initial radius (20%) spreads are kept from the earlier
    defaults; the old ``gain`` (25%), ``noise`` (30%), ``bias_um_s`` (8 um/s) and
    ``resonance`` (10%) spreads are replaced by the fitted ranges above. Refit the table
    whenever the default physics changes (``factors_on_defaults`` in the benchmark's JSON).
    """

    drive: tuple = (1.0, 1.0)
    resonance_scale: tuple = (1.0, 1.0)
    noise_scale: tuple = (1.0, 1.0)
    pzt: tuple = (1.0, 1.0)
    burst: tuple = (1.0, 1.0)
    gain: float = 0.0
    gain_rotation_deg: float = 0.0
    bias_um_s: float = 0.0
    resonance: float = 0.0
    noise: float = 0.0
    flow: float = 0.0
    radius: float = 0.0

    _RANGES = ("drive", "resonance_scale", "noise_scale", "pzt", "burst")

    def __post_init__(self) -> None:
        for name in self._RANGES:
            lo, hi = (float(v) for v in getattr(self, name))
            if not 0 < lo <= hi:
                raise ValueError(f"randomize.{name} must be a range (low, high) with "
                                 f"0 < low <= high, got {getattr(self, name)}")
            setattr(self, name, (lo, hi))

    @classmethod
    def default(cls) -> Randomization:
        """Ranges that contain every fitted bench session with a margin (see the class doc)."""
        return cls(drive=(0.75, 2.25), resonance_scale=(0.6, 1.5), noise_scale=(0.33, 1.05),
                   pzt=(0.35, 2.7), gain_rotation_deg=15.0, flow=0.3, radius=0.2)

    @staticmethod
    def apply_factors(cfg: PhysicsConfig, drive: float = 1.0, pzt=None, noise: float = 1.0,
                      burst: float = 1.0, resonance: float = 1.0) -> PhysicsConfig:
        """``cfg`` with per-session factors: the one definition of how they act.

        PZT *i*'s open-channel velocity at the reference drive, ``g_i + b``, becomes
        ``drive * pzt_i * (g_i + b)`` and the bias ``drive * b`` (so the gains become
        ``drive * (pzt_i (g_i + b) - b)``); ``noise_um`` is multiplied by ``noise``,
        ``burst_shape`` by ``burst`` and ``bubble_radius_um`` by ``resonance``. Factors
        compose by multiplication.
        """
        gain = np.asarray(cfg.gain_um_s, dtype=np.float64)
        bias = np.asarray(cfg.bias_um_s, dtype=np.float64)
        e = np.ones(len(gain)) if pzt is None else np.asarray(pzt, dtype=np.float64)
        if e.shape != (len(gain),):
            raise ValueError(f"pzt factors: expected {len(gain)} values, got {e.shape}")
        new_gain = drive * (e[:, None] * (gain + bias) - bias)
        return replace(cfg, gain_um_s=tuple(map(tuple, new_gain)), bias_um_s=tuple(drive * bias),
                       noise_um=cfg.noise_um * noise, burst_shape=cfg.burst_shape * burst,
                       bubble_radius_um=cfg.bubble_radius_um * resonance)

    def sample(self, cfg: PhysicsConfig, rng: np.random.Generator) -> PhysicsConfig:
        """A randomised copy of ``cfg``."""
        ranges = self._RANGES
        if not (any(getattr(self, n)[0] != getattr(self, n)[1] for n in ranges)
                or any(getattr(self, f.name) for f in fields(self) if f.name not in ranges)):
            return cfg

        def draw(name: str, size: int | None = None):
            lo, hi = getattr(self, name)
            return np.exp(rng.uniform(np.log(lo), np.log(hi), size=size))

        n = len(cfg.gain_um_s)
        cfg = self.apply_factors(cfg, drive=float(draw("drive")), pzt=draw("pzt", n),
                                 noise=float(draw("noise_scale")), burst=float(draw("burst")),
                                 resonance=float(draw("resonance_scale")))
        gain = np.asarray(cfg.gain_um_s, dtype=np.float64)
        scale = 1 + self.gain * rng.uniform(-1, 1, size=(len(gain), 1))
        angle = np.radians(self.gain_rotation_deg) * rng.uniform(-1, 1, size=len(gain))
        c, s = np.cos(angle), np.sin(angle)
        gain = np.stack([c * gain[:, 0] - s * gain[:, 1], s * gain[:, 0] + c * gain[:, 1]], 1)
        gain = gain * scale
        bias = np.asarray(cfg.bias_um_s) + self.bias_um_s * rng.uniform(-1, 1, size=2)
        return replace(
            cfg, gain_um_s=tuple(map(tuple, gain)), bias_um_s=tuple(bias),
            bubble_radius_um=cfg.bubble_radius_um * (1 + self.resonance * rng.uniform(-1, 1)),
            noise_um=cfg.noise_um * (1 + self.noise * rng.uniform(-1, 1)),
            flow_speed_um_s=cfg.flow_speed_um_s * (1 + self.flow * rng.uniform(-1, 1)),
            radius_um=cfg.radius_um * (1 + self.radius * rng.uniform(-1, 1)),
        )


def vpp_factor(vpp: np.ndarray | float, cfg: PhysicsConfig) -> np.ndarray | float:
    """The push's voltage factor: ``(Vpp / vpp_ref)^2`` up to ``vpp_ref`` (linear acoustics:
    force ~ pressure^2 ~ Vpp^2) and ``(Vpp / vpp_ref)^vpp_exponent`` above it, where the
    lab's bench saturates. The lab's logs span 10-14 V (``vpp_ref`` = 10), so the exponent
    above is fitted and the square below is the textbook law, not a fit."""
    r = np.asarray(vpp, dtype=np.float64) / cfg.vpp_ref
    out = np.where(r <= 1.0, r * r, np.power(np.maximum(r, 1.0), cfg.vpp_exponent))
    return float(out) if out.ndim == 0 else out


def minnaert_frequency_hz(radius_um: np.ndarray | float) -> np.ndarray | float:
    """Minnaert resonance of an air bubble in water: ``f0 = 3.28 / R0[m]`` Hz."""
    return 3.28 / (np.asarray(radius_um) * 1e-6)


def resonance_response(freq_hz: np.ndarray | float, cfg: PhysicsConfig) -> np.ndarray:
    """Relative radiation-force response of the cluster at ``freq_hz`` (1 at ``freq_ref_hz``).

    Averages the cross-section ``R0^2 / [((f0/f)^2 - 1)^2 + delta^2]`` over a log-normal
    bubble-size distribution (median ``bubble_radius_um``, sigma ``bubble_radius_spread``).
    """
    radii = cfg.bubble_radius_um * np.exp(cfg.bubble_radius_spread * _GAUSS_NODES)
    f0 = minnaert_frequency_hz(radii)

    def sigma(f: np.ndarray) -> np.ndarray:
        f = np.asarray(f, dtype=np.float64)[..., None]
        return (_GAUSS_WEIGHTS * radii ** 2 / (((f0 / f) ** 2 - 1) ** 2 + cfg.damping ** 2)).sum(-1)

    return sigma(freq_hz) / sigma(cfg.freq_ref_hz)


# Gauss-Hermite nodes for the log-normal average (probabilists' convention, normalised).
_GAUSS_NODES, _GAUSS_WEIGHTS = np.polynomial.hermite_e.hermegauss(15)
_GAUSS_WEIGHTS = _GAUSS_WEIGHTS / _GAUSS_WEIGHTS.sum()


def faxen_parallel(gap_over_radius: float) -> float:
    """Mobility factor for motion parallel to a plane wall (Faxen's series).

    ``1 - 9/16 a + 1/8 a^3 - 45/256 a^4 - 1/16 a^5`` with ``a = R / (R + gap)``.
    """
    a = 1.0 / (1.0 + max(gap_over_radius, 0.0))
    return 1 - 9 / 16 * a + a ** 3 / 8 - 45 / 256 * a ** 4 - a ** 5 / 16


def brenner_normal(gap_over_radius: float) -> float:
    """Mobility factor for motion normal to a wall (Brenner 1961, Bevan & Prieve 2000 fit).

    ``(6 h^2 + 2 h R) / (6 h^2 + 9 h R + 2 R^2)`` with ``h`` the gap; floored at 0.05 so a
    swarm in contact can still leave the wall (it is not a rigid sphere).
    """
    h = max(gap_over_radius, 0.0)
    return max((6 * h * h + 2 * h) / (6 * h * h + 9 * h + 2), 0.05)


class FlowField:
    """Flow velocity (um/s per unit mean speed) over a layout, derived from its geometry.

    The direction field is the gradient of a potential solved on the free mask
    (Laplace equation, potential 1 at the inlet and 0 at the outlet, no flux through the
    walls), which follows every bend and branch. Its magnitude is shaped across the
    channel by the Poiseuille profile: at a point at distance ``d`` from the wall in a
    channel of local half-width ``b``, ``s = 1.5 (1 - (1 - d/b)^2)``, whose mean across
    the section is 1 and which vanishes at the walls. The field is normalised so that
    the cross-sectional mean speed at the inlet is 1.
    """

    def __init__(self, layout: Layout) -> None:
        if layout.inlet is None or layout.outlet is None or not layout.inlet.any() \
                or not layout.outlet.any():
            raise LayoutError(f"layout '{layout.name}' has no inlet/outlet for flow: give "
                              "inlet= and outlet= edges (from_mask) or use a layout with ports")
        mask = layout.mask
        phi = _solve_potential(mask, layout.inlet, layout.outlet)
        gy, gx = np.gradient(phi)
        speed = np.hypot(gx, gy)
        dist = layout.clearance + 0.5
        half = layout.half_width
        profile = 1.5 * (1 - (1 - np.clip(dist / half, 0, 1)) ** 2)
        with np.errstate(invalid="ignore", divide="ignore"):
            ux = np.where(speed > 0, -gx / speed, 0.0)
            uy = np.where(speed > 0, -gy / speed, 0.0)
        # Mean speed through a section ~ |grad phi| (flux conservation of potential flow).
        magnitude = speed * profile
        ref = np.mean(speed[layout.inlet]) if layout.inlet.any() else 1.0
        magnitude = magnitude / max(ref, 1e-12)
        self.vx = np.where(mask, ux * magnitude, 0.0).astype(np.float32)
        self.vy = np.where(mask, uy * magnitude, 0.0).astype(np.float32)
        self.potential = phi

    def at(self, x: float, y: float) -> tuple[float, float]:
        """Flow velocity (per unit mean speed) at mask position (x, y), nearest pixel."""
        h, w = self.vx.shape
        ix = min(max(int(x + 0.5), 0), w - 1)
        iy = min(max(int(y + 0.5), 0), h - 1)
        return float(self.vx[iy, ix]), float(self.vy[iy, ix])


def _solve_potential(mask: np.ndarray, inlet: np.ndarray, outlet: np.ndarray) -> np.ndarray:
    """Solve Laplace(phi) = 0 on free pixels, phi=1 at inlet, 0 at outlet, Neumann walls."""
    h, w = mask.shape
    index = -np.ones((h, w), dtype=np.int64)
    free = np.argwhere(mask)
    index[mask] = np.arange(len(free))
    n = len(free)
    rows, cols = [], []
    for dy, dx in ((0, 1), (1, 0)):
        a = index[: h - dy, : w - dx]
        b = index[dy:, dx:]
        ok = (a >= 0) & (b >= 0)
        rows.append(a[ok])
        cols.append(b[ok])
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    adj = coo_matrix((np.ones(len(r)), (r, c)), shape=(n, n))
    adj = (adj + adj.T).tocsr()
    degree = np.asarray(adj.sum(axis=1)).ravel()
    fixed = np.zeros(n, dtype=bool)
    value = np.zeros(n)
    fixed[index[inlet]] = True
    value[index[inlet]] = 1.0
    fixed[index[outlet]] = True
    unknown = ~fixed
    lap = (coo_matrix((degree, (np.arange(n), np.arange(n))), shape=(n, n)) - adj).tocsr()
    a_uu = lap[unknown][:, unknown]
    rhs = -lap[unknown][:, fixed] @ value[fixed]
    sol = value.copy()
    if unknown.any():
        # Pixels cut off from both ports get a singular row; a tiny shift keeps it solvable.
        a_uu = a_uu + coo_matrix((np.full(int(unknown.sum()), 1e-9),
                                  (np.arange(int(unknown.sum())),) * 2)).tocsr()
        sol[unknown] = spsolve(a_uu.tocsc(), rhs)
    phi = np.zeros((h, w))
    phi[mask] = sol
    # Outside the channel, continue the potential smoothly for the gradient at walls.
    _, (iy, ix) = ndi.distance_transform_edt(~mask, return_indices=True)
    return phi[iy, ix]


@dataclass
class SwarmState:
    """State of the swarm: position (mask px), radius (um), time, contact flags."""

    x: float
    y: float
    radius_um: float
    t: float = 0.0
    on_wall: bool = False
    collided: bool = False
    wall_normal: tuple = (0.0, 0.0)
    pending: list = field(default_factory=list)  # commands waiting out the latency


class SwarmPhysics:
    """Steps the swarm one camera frame at a time over a :class:`Layout`.

    ``drive`` is an array (n_pzt, 2) of (frequency Hz, Vpp) per PZT; Vpp 0 is off.
    """

    def __init__(self, layout: Layout, cfg: PhysicsConfig | None = None,
                 flow: FlowField | None = None) -> None:
        self.layout = layout
        self.cfg = cfg or PhysicsConfig()
        self.flow = flow
        self._prepare_grids()
        self.set_config(self.cfg)
        self._noise = np.zeros((0, 2))
        self._noise_i = 0

    def set_config(self, cfg: PhysicsConfig) -> None:
        """Use new parameters (e.g. a domain-randomised sample) from the next step on."""
        self.cfg = cfg
        self.gain_px = np.asarray(cfg.gain_um_s, dtype=np.float64) / self.layout.um_per_px
        if self.gain_px.shape != (cfg.n_pzt, 2):
            raise ValueError(f"gain_um_s has shape {self.gain_px.shape}, expected "
                             f"({cfg.n_pzt}, 2)")
        self.bias_px = np.asarray(cfg.bias_um_s, dtype=np.float64) / self.layout.um_per_px
        self.dt = 1.0 / cfg.fps
        self._response_cache: dict[float, float] = {}
        self._velocity_cache: dict[bytes, tuple[float, float]] = {}
        self._noise = np.zeros((0, 2))
        self._noise_i = 0

    def reset(self, x: float, y: float, rng: np.random.Generator) -> SwarmState:
        """A swarm at (x, y) mask px with the configured radius."""
        self.reseed(rng)
        return SwarmState(float(x), float(y), float(self.cfg.radius_um))

    def reseed(self, rng: np.random.Generator) -> None:
        """Draw the random motion from ``rng`` from the next frame on; the state stays."""
        self.rng = rng
        self._noise = np.zeros((0, 2))
        self._noise_i = 0

    def response(self, freq_hz: float) -> float:
        """Cached :func:`resonance_response` at one frequency."""
        key = round(float(freq_hz), -3)
        r = self._response_cache.get(key)
        if r is None:
            r = float(resonance_response(key, self.cfg))
            self._response_cache[key] = r
        return r

    def drive_velocity_px(self, drive: np.ndarray, radius_um: float) -> tuple[float, float]:
        """Drift velocity (px/s) from a drive (n_pzt, 2) of (freq, Vpp), before walls."""
        key = drive.tobytes()
        base = self._velocity_cache.get(key)
        if base is None:
            cfg = self.cfg
            on = np.flatnonzero(drive[:, 1] > 0)
            k = np.array([vpp_factor(drive[i, 1], cfg) * self.response(drive[i, 0])
                          for i in on])
            v = (k[:, None] * self.gain_px[on]).sum(0) + k.sum() * self.bias_px if len(on) \
                else np.zeros(2)
            base = (float(v[0]), float(v[1]))
            if len(self._velocity_cache) < 4096:
                self._velocity_cache[key] = base
        size = (radius_um / self.cfg.radius_ref_um) ** self.cfg.size_exponent
        return base[0] * size, base[1] * size

    def _noise_sample(self) -> tuple[float, float, float]:
        """Random displacement (px) and burst factor of one frame, drawn in blocks."""
        if self._noise_i >= len(self._noise):
            cfg = self.cfg
            block = self.rng.standard_t(cfg.noise_dof, size=(1024, 2)) * cfg.noise_um
            norm = np.hypot(block[:, 0], block[:, 1])
            over = norm > cfg.noise_clip_um
            block[over] *= (cfg.noise_clip_um / norm[over])[:, None]
            burst = (self.rng.gamma(cfg.burst_shape, 1.0 / cfg.burst_shape, size=1024)
                     if cfg.burst_shape > 0 else np.ones(1024))
            self._noise = np.column_stack([block / self.layout.um_per_px, burst]).tolist()
            self._noise_i = 0
        n = self._noise[self._noise_i]
        self._noise_i += 1
        return n[0], n[1], n[2]

    def _clearance(self, x: float, y: float) -> float:
        """Bilinear clearance (px) at (x, y); plain Python lists: this is the hot path."""
        rows = self._rows
        x = min(max(x, 0.0), self._w1)
        y = min(max(y, 0.0), self._h1)
        x0, y0 = min(int(x), self._w2), min(int(y), self._h2)
        fx, fy = x - x0, y - y0
        r0, r1 = rows[y0], rows[y0 + 1]
        top = r0[x0] + (r0[x0 + 1] - r0[x0]) * fx
        bottom = r1[x0] + (r1[x0 + 1] - r1[x0]) * fx
        return top + (bottom - top) * fy

    def _normal(self, x: float, y: float) -> tuple[float, float]:
        """Unit vector pointing away from the nearest wall (clearance gradient)."""
        ix = min(max(int(x + 0.5), 0), self._w1i)
        iy = min(max(int(y + 0.5), 0), self._h1i)
        return self._nx[iy][ix], self._ny[iy][ix]

    def _prepare_grids(self) -> None:
        clear = self.layout.clearance.astype(np.float64)
        if min(clear.shape) < 2:
            raise LayoutError(f"layout '{self.layout.name}' is smaller than 2x2 px")
        self._rows = clear.tolist()
        h, w = clear.shape
        self._w1, self._h1, self._w2, self._h2 = w - 1.0, h - 1.0, w - 2, h - 2
        self._w1i, self._h1i = w - 1, h - 1
        gy, gx = np.gradient(clear)
        norm = np.hypot(gx, gy)
        ok = norm > 1e-9
        self._nx = np.where(ok, gx / np.where(ok, norm, 1), 0.0).tolist()
        self._ny = np.where(ok, gy / np.where(ok, norm, 1), 0.0).tolist()

    def step(self, state: SwarmState, drive: np.ndarray) -> SwarmState:
        """Advance one frame in place and return the state.

        ``state.collided`` is set when the move was blocked (Algorithm 2's collision);
        ``state.on_wall`` when the swarm ends the frame in contact with a wall.
        """
        cfg = self.cfg
        if cfg.latency_frames:
            state.pending.append(np.array(drive, dtype=np.float64))
            drive = state.pending.pop(0) if len(state.pending) > cfg.latency_frames else None
        # Wall checks use at least half a pixel: a swarm shrunk to nothing must not
        # slip through walls (the env ends the episode below radius_min_um anyway).
        radius_px = max(state.radius_um / self.layout.um_per_px, 0.5)
        ex, ey, burst = self._noise_sample()
        if drive is not None:
            vx, vy = self.drive_velocity_px(drive, state.radius_um)
            vx, vy = vx * burst, vy * burst
        else:
            vx = vy = 0.0
        if self.flow is not None and cfg.flow_speed_um_s:
            speed = cfg.flow_speed_um_s * (1 + cfg.flow_pulse_amplitude *
                                           math.sin(2 * math.pi * cfg.flow_pulse_hz * state.t))
            fx, fy = self.flow.at(state.x, state.y)
            scale = cfg.flow_coupling * speed / self.layout.um_per_px
            vx += fx * scale
            vy += fy * scale
        clear = self._clearance(state.x, state.y)
        gap = (clear - radius_px) / max(radius_px, 1e-9)
        nx, ny = self._normal(state.x, state.y)
        if cfg.wall_mobility and (nx or ny):
            vn = vx * nx + vy * ny
            tx, ty = vx - vn * nx, vy - vn * ny
            par = faxen_parallel(gap)
            nor = brenner_normal(gap) if vn < 0 else par  # leaving the wall is not hindered
            vx, vy = tx * par + vn * nor * nx, ty * par + vn * nor * ny
        # Algorithm 2 judges the commanded move (drive and flow): try it, retry at half
        # amplitude, else it is a collision and the swarm slides. Random motion is applied
        # after it the same way, but a random jump into a wall is not the agent's collision.
        state.collided = not self._move(state, vx * self.dt, vy * self.dt, radius_px, nx, ny)
        self._move(state, ex, ey, radius_px, nx, ny)
        if state.collided:
            state.radius_um = max(state.radius_um * cfg.shrink_on_collision, 0.0)
        elif cfg.aggregation_rate:
            state.radius_um = min(state.radius_um * (1 + cfg.aggregation_rate * self.dt),
                                  cfg.radius_max_um)
        radius_px = max(state.radius_um / self.layout.um_per_px, 0.5)
        state.on_wall = self._clearance(state.x, state.y) - radius_px < \
            cfg.contact_um / self.layout.um_per_px
        state.wall_normal = self._normal(state.x, state.y) if state.on_wall else (0.0, 0.0)
        state.t += self.dt
        return state

    def _move(self, state: SwarmState, dx: float, dy: float, radius_px: float, nx: float,
              ny: float) -> bool:
        """Try a move, then half of it; if both are blocked slide along the wall.

        Returns False when the move was blocked (it slid or stayed).
        """
        if self._try(state, dx, dy, radius_px) or self._try(state, dx / 2, dy / 2, radius_px):
            return True
        mx, my = self._normal(state.x + dx, state.y + dy)
        if not (mx or my):
            mx, my = nx, ny
        dn = dx * mx + dy * my
        if dn < 0:  # drop the component into the wall: slide along it
            dx, dy = dx - dn * mx, dy - dn * my
        if not self._try(state, dx, dy, radius_px):
            self._try(state, dx / 2, dy / 2, radius_px)
        return False

    def _try(self, state: SwarmState, dx: float, dy: float, radius_px: float) -> bool:
        # Check points along the move no farther apart than half a radius, so that a long
        # jump cannot tunnel through a thin wall.
        n = max(1, math.ceil(math.hypot(dx, dy) / max(0.5 * radius_px, 0.5)))
        for k in range(n, 0, -1):
            if self._clearance(state.x + dx * k / n, state.y + dy * k / n) < radius_px:
                return False
        state.x, state.y = state.x + dx, state.y + dy
        return True
