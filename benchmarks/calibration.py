"""Calibrate the swarm simulator to the lab's real bench logs and report sim vs real.

Usage::

    python benchmarks/calibration.py [--logs DIR] [--quick] [--out FILE]

What it does:

1. Loads the bench logs (``*.csv`` in ``--logs``, default ``../shared/data/bench-logs``):
   one row per camera frame on the vascular chip (831x831 px region at
   ``BENCH_UM_PER_PX`` = 2 um/px: the blob area median ~130 px is a ~15 um swarm);
   ``piezo`` 1..8 is PZT 0..7 in ``BENCH_DIRECTIONS`` order; an episode starts where
   ``state`` resets; ``blue_area`` gives the swarm's radius ``sqrt(blue_area / pi)`` px.
   Statistics stay in bench px/frame; um are converted with the layout's ``um_per_px``.
2. Computes :func:`motion_statistics` (the single statistics function used for the real
   logs and for the simulator alike) on integer-pixel positions.
3. Replays the logged action sequences (same piezo, Vpp, frequency per frame, same episode
   starts and start positions) through :class:`~microdreamer.physics.SwarmPhysics` on the
   chip mask at full resolution (:func:`replay`; the swarm radius follows the logged blob,
   capped at the simulated clearance), rounds the simulated positions to integer pixels
   as the tracker does, and computes the same statistics.
4. Fits the per-PZT gains and the bias (to the open-channel drift, :func:`open_channel`,
   with the drive-weighted gains summing to zero), the latency, the burst shape and the
   noise scale/degrees of freedom (:func:`fit`), and reports real vs fitted sim vs the
   ``lab-sim`` preset as a table, a PNG and ``benchmarks/results/calibration.json``
   (written by ``common.write_result``; headline: relative errors of the smoothed median
   and the p90 per-frame displacement and of the drift per PZT, plus the plain median's
   and the open-channel drift's errors).

Definitions (see :func:`motion_statistics` and :func:`relative_errors`):

* per-frame displacement ``|p[t+1] - p[t]|`` (px) between consecutive rows of one episode;
* drift of PZT *i* at lag *k*: the mean displacement vector ``p[t+1] - p[t]`` over the frames
  whose command ``k`` rows earlier (``piezo[t-k]``, same episode) was PZT *i*; the bench
  answers a command after a few frames, so the drift grows with the lag up to ~4-5 frames.
  The headline uses ``DRIFT_LAG``; the whole lag profile is reported;
* spread of PZT *i*: the per-axis standard deviation of those displacements;
* ``drift_rel_err``: mean over the 8 PZTs of ``|drift_sim_i - drift_real_i| / |drift_real_i|``
  (a vector error, so direction errors count as well as magnitude).
"""

from __future__ import annotations

import csv
import itertools
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from common import parser, write_result  # noqa: E402

from microdreamer.layouts import Layout, from_mask  # noqa: E402
from microdreamer.physics import (  # noqa: E402
    BENCH_DIRECTIONS,
    BENCH_UM_PER_PX,
    PhysicsConfig,
    SwarmPhysics,
    resonance_response,
)

DEFAULT_LOGS = Path(__file__).resolve().parents[2] / "shared" / "data" / "bench-logs"
CHIP_NAME = "default_segmentation_vascular_large.png"
NAME = "calibration"
N_PZT = 8
DRIFT_LAG = 4                 # lag (frames) of the headline drift
LAGS = tuple(range(9))        # lags of the reported drift profile
PZT_NAMES = ("down", "right", "left", "up", "down-right", "down-left", "up-right", "up-left")
TARGET = 0.15
CDF_AT = (0, 1, 1.414, 2, 3, 5, 10, 20)  # px: the displacement CDF is reported at these
SPEED_CAP = 2.5               # gain fit: |V_i| <= this x the fastest real drift (um/s)
OPEN_MARGIN_PX = 2.0          # "open channel": clearance >= blob radius + this margin (px)


# ----------------------------------------------------------------------------- data
@dataclass
class BenchLog:
    """The logged frames: integer positions, commands and episode starts (one row a frame)."""

    x: np.ndarray          # (N,) int, px
    y: np.ndarray          # (N,) int, px
    piezo: np.ndarray      # (N,) int, 0 = off, 1..8 = PZT 0..7
    vpp: np.ndarray        # (N,) float, V
    freq: np.ndarray       # (N,) float, Hz
    start: np.ndarray      # (N,) bool, True on the first row of an episode
    radius_px: np.ndarray | None = None  # (N,) float, blob radius sqrt(blue_area / pi), px
    files: tuple = ()

    def __len__(self) -> int:
        return len(self.x)

    def subset(self, rows: np.ndarray | slice) -> BenchLog:
        """Rows ``rows`` as a log of their own (its first row starts an episode)."""
        sub = BenchLog(self.x[rows], self.y[rows], self.piezo[rows], self.vpp[rows],
                       self.freq[rows], self.start[rows].copy(),
                       None if self.radius_px is None else self.radius_px[rows], self.files)
        if len(sub):
            sub.start[0] = True
        return sub


def episode_starts(state: np.ndarray) -> np.ndarray:
    """True on the first row of each episode: row 0 and wherever ``state`` does not grow."""
    state = np.asarray(state)
    return np.r_[True, state[1:] <= state[:-1]] if len(state) else np.zeros(0, bool)


def load_logs(log_dir: str | Path, max_rows: int | None = None) -> BenchLog:
    """Read every ``*.csv`` bench log in ``log_dir`` (sorted by name), concatenated.

    ``max_rows`` keeps the first rows of each file (a quick subset). Raises
    ``FileNotFoundError`` with the fix when the folder or its logs are missing.
    """
    log_dir = Path(log_dir)
    if not log_dir.is_dir():
        raise FileNotFoundError(f"bench-log folder '{log_dir}' does not exist: pass --logs DIR "
                                "with the lab's CSV logs (../shared/data/bench-logs)")
    files = sorted(log_dir.glob("*.csv"))
    if not files:
        raise FileNotFoundError(f"no *.csv bench logs in '{log_dir}': pass --logs DIR")
    need = ["state", "agent_location_x", "agent_location_y", "piezo", "vpp", "frequency"]
    parts = []
    for f in files:
        table = _read_columns(f, max_rows)
        missing = [c for c in need if c not in table]
        if missing:
            raise ValueError(f"bench log '{f}' lacks column(s) {missing}")
        parts.append((table, episode_starts(table["state"])))
    cat = np.concatenate
    return BenchLog(
        x=cat([t["agent_location_x"].astype(np.int64) for t, _ in parts]),
        y=cat([t["agent_location_y"].astype(np.int64) for t, _ in parts]),
        piezo=cat([t["piezo"].astype(np.int64) for t, _ in parts]),
        vpp=cat([t["vpp"] for t, _ in parts]),
        freq=cat([t["frequency"] for t, _ in parts]),
        start=cat([s for _, s in parts]),
        radius_px=(cat([np.sqrt(np.clip(t["blue_area"], 1, None) / np.pi) for t, _ in parts])
                   if all("blue_area" in t for t, _ in parts) else None),
        files=tuple(f.name for f in files),
    )


def _read_columns(path: Path, max_rows: int | None) -> dict[str, np.ndarray]:
    """The numeric columns of one CSV log as float arrays (non-numeric columns are skipped)."""
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            raise ValueError(f"bench log '{path}' is empty: expected a CSV header row")
        rows = list(itertools.islice(reader, max_rows))
    table = {}
    for i, name in enumerate(header):
        try:
            table[name] = np.array([float(r[i]) for r in rows], dtype=np.float64)
        except (ValueError, IndexError):
            continue  # text columns (terminated, truncated, ...) are not needed here
    return table


def load_chip(log_dir: str | Path) -> Layout:
    """The bench's vascular chip at full resolution, ``BENCH_UM_PER_PX`` (``chips/`` beside
    the logs)."""
    path = Path(log_dir).resolve().parent / "chips" / CHIP_NAME
    if not path.exists():
        path = DEFAULT_LOGS.parent / "chips" / CHIP_NAME
    if not path.exists():
        raise FileNotFoundError(f"chip mask '{CHIP_NAME}' not found beside the logs "
                                f"('{Path(log_dir).parent / 'chips'}')")
    return from_mask(path, um_per_px=BENCH_UM_PER_PX, max_side_px=None)


# ----------------------------------------------------------------------------- statistics
def _interp_quantile(values: np.ndarray, q: float) -> float:
    """Quantile of a discrete sample with a piecewise-linear mid-step CDF.

    Integer-pixel displacements take few values (0, 1, 1.41, 2, ...), so the plain median
    jumps between them; this variant moves smoothly with the distribution (used for
    fitting and reported beside the plain quantiles).
    """
    v, c = np.unique(np.round(values, 6), return_counts=True)
    cdf = np.cumsum(c) / c.sum()
    mid = cdf - c / c.sum() / 2
    return float(np.interp(q, mid, v))


def motion_statistics(x: np.ndarray, y: np.ndarray, piezo: np.ndarray, start: np.ndarray,
                      n_pzt: int = N_PZT, lags: tuple = LAGS,
                      drift_lag: int = DRIFT_LAG, open_frames: np.ndarray | None = None) -> dict:
    """Motion statistics of a tracked trajectory, the same for real logs and simulator.

    Positions are rounded to integer pixels first (as the bench's tracker reports them).
    Displacements ``d[t] = p[t+1] - p[t]`` are taken only within an episode (``start[t+1]``
    False). ``piezo`` is 0 (off) or 1..n_pzt.

    Returns a dict with:

    * ``displacement``: n, mean, median, p90, p99 of ``|d|`` (px/frame), the fraction of
      zero moves, ``median_interp``/``p90_interp`` (:func:`_interp_quantile`) and ``cdf``:
      the fraction of ``|d| <= v`` for ``v`` in ``CDF_AT``;
    * ``drift``: (n_pzt, 2) mean ``d[t]`` over frames with ``piezo[t - drift_lag] == i+1``
      (the command ``drift_lag`` rows earlier, same episode), px/frame; ``spread``: the
      per-axis std of those ``d[t]``; ``count``: frames per PZT;
    * ``drift_by_lag``: {lag: (n_pzt, 2)} for every lag in ``lags``, and
      ``along_by_lag``: the drift projected on each PZT's ideal direction;
    * ``mean_motion``: mean ``d`` over all frames (the net bias of the run);
    * with ``open_frames`` ((N,) bool: row ``t`` is in open channel, see
      :func:`open_channel`): ``drift_open``/``count_open``, the drift at ``drift_lag`` over
      the frames whose start ``p[t]`` is in open channel (used to fit the gains free of wall
      blocking).
    """
    x = np.rint(np.asarray(x, dtype=np.float64))
    y = np.rint(np.asarray(y, dtype=np.float64))
    piezo = np.asarray(piezo, dtype=np.int64)
    start = np.asarray(start, dtype=bool)
    n = len(x)
    if not (len(y) == len(piezo) == len(start) == n):
        raise ValueError("motion_statistics: x, y, piezo and start must have the same length")
    episode = np.cumsum(start) if n else np.zeros(0, np.int64)
    dx, dy = np.diff(x), np.diff(y)
    ok = episode[1:] == episode[:-1]
    mag = np.hypot(dx, dy)[ok]
    out: dict = {}
    if len(mag):
        out["displacement"] = {
            "n": int(len(mag)), "mean": float(mag.mean()), "median": float(np.median(mag)),
            "p90": float(np.percentile(mag, 90)), "p99": float(np.percentile(mag, 99)),
            "zero_frac": float((mag == 0).mean()),
            "median_interp": _interp_quantile(mag, 0.5),
            "p90_interp": _interp_quantile(mag, 0.9),
            "cdf": {str(v): float((mag <= v + 1e-3).mean()) for v in CDF_AT},
        }
    else:
        out["displacement"] = {"n": 0}
    t = np.arange(len(dx))
    dirs = BENCH_DIRECTIONS if n_pzt == 8 else BENCH_DIRECTIONS[:n_pzt]

    def per_pzt(lag: int, only: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        c = t - lag
        valid = ok & (c >= 0)
        if only is not None:
            valid &= only
        valid[valid] &= episode[c[valid]] == episode[t[valid]]
        cmd = np.where(valid, piezo[np.clip(c, 0, None)], -1)
        mean = np.full((n_pzt, 2), np.nan)
        std = np.full((n_pzt, 2), np.nan)
        count = np.zeros(n_pzt, np.int64)
        for i in range(n_pzt):
            sel = cmd == i + 1
            count[i] = sel.sum()
            if count[i]:
                mean[i] = dx[sel].mean(), dy[sel].mean()
                std[i] = dx[sel].std(), dy[sel].std()
        return mean, std, count

    by_lag = {lag: per_pzt(lag)[0] for lag in lags}
    drift, spread, count = per_pzt(drift_lag)
    out.update(
        drift_lag=drift_lag, drift=drift, spread=spread, count=count,
        drift_by_lag=by_lag,
        along_by_lag={lag: (d * dirs).sum(1) for lag, d in by_lag.items()},
        mean_motion=np.array([dx[ok].mean(), dy[ok].mean()]) if ok.any() else np.zeros(2),
    )
    if open_frames is not None:
        o = np.asarray(open_frames, dtype=bool)
        if len(o) != n:
            raise ValueError("motion_statistics: open_frames must have one entry per row")
        d_open, _, c_open = per_pzt(drift_lag, o[:-1])
        out.update(drift_open=d_open, count_open=c_open, open_frac=float(o[:-1][ok].mean())
                   if ok.any() else 0.0)
    return out


def open_channel(layout: Layout, x: np.ndarray, y: np.ndarray, radius_px: np.ndarray,
                 margin_px: float = OPEN_MARGIN_PX) -> np.ndarray:
    """(N,) bool: the integer position (x, y) has clearance >= ``radius_px + margin_px``
    (the same test for the logged and the simulated positions, with the logged blob
    radius)."""
    h, w = layout.mask.shape
    ix = np.clip(np.rint(x).astype(np.int64), 0, w - 1)
    iy = np.clip(np.rint(y).astype(np.int64), 0, h - 1)
    return layout.clearance[iy, ix] >= np.asarray(radius_px) + margin_px


def blob_radius_px(log: BenchLog, cfg: PhysicsConfig, um_per_px: float) -> np.ndarray:
    """(N,) swarm radius per row in px: the logged blob's ``sqrt(blue_area / pi)``, or
    ``cfg.radius_um`` where the logs carry no blob area."""
    if log.radius_px is None:
        return np.full(len(log), cfg.radius_um / um_per_px)
    return log.radius_px


def log_statistics(log: BenchLog, layout: Layout | None = None, **kw) -> dict:
    """:func:`motion_statistics` of a :class:`BenchLog` (with ``layout``: also the
    open-channel drift, :func:`open_channel` of the logged positions)."""
    if layout is not None:
        r = blob_radius_px(log, PhysicsConfig(), layout.um_per_px)
        kw["open_frames"] = open_channel(layout, log.x, log.y, r)
    return motion_statistics(log.x, log.y, log.piezo, log.start, **kw)


def relative_errors(sim: dict, real: dict) -> dict:
    """Relative errors of sim vs real statistics (the headline definitions).

    ``drift_rel_err``: mean over PZTs of ``|drift_sim_i - drift_real_i| / |drift_real_i|``
    (PZTs never commanded in the data left out);
    ``drift_norm_rel_err``: ``||drift_sim - drift_real||_F / ||drift_real||_F``;
    ``spread_rel_err``: mean over PZTs and axes of ``|spread_sim / spread_real - 1|``;
    ``lag_profile_rel_err``: the norm ratio over all lags of the drift along each PZT.
    """
    ds, dr = sim["displacement"], real["displacement"]
    err = {k: abs(ds[k] / dr[k] - 1) for k in ("median", "p90", "mean", "p99",
                                               "median_interp", "p90_interp")}
    a, b = sim["drift"], real["drift"]
    with np.errstate(invalid="ignore", divide="ignore"):
        per = np.linalg.norm(a - b, axis=1) / np.linalg.norm(b, axis=1)
        spread = np.abs(sim["spread"] / real["spread"] - 1)
    used = np.isfinite(per)  # PZTs never commanded in the data are left out
    prof_s = np.stack([sim["along_by_lag"][k] for k in sorted(real["along_by_lag"])])
    prof_r = np.stack([real["along_by_lag"][k] for k in sorted(real["along_by_lag"])])
    out_open = {}
    if "drift_open" in sim and "drift_open" in real:
        with np.errstate(invalid="ignore", divide="ignore"):
            po = (np.linalg.norm(sim["drift_open"] - real["drift_open"], axis=1)
                  / np.linalg.norm(real["drift_open"], axis=1))
        uo = np.isfinite(po)
        out_open = {"drift_open_rel_err": float(po[uo].mean()) if uo.any() else 0.0,
                    "drift_open_rel_err_per_pzt": po.tolist()}
    return {**out_open,
        "displacement_median_rel_err": err["median"],
        "displacement_p90_rel_err": err["p90"],
        "drift_rel_err": float(per[used].mean()) if used.any() else 0.0,
        "displacement_mean_rel_err": err["mean"],
        "displacement_p99_rel_err": err["p99"],
        "displacement_median_interp_rel_err": err["median_interp"],
        "displacement_p90_interp_rel_err": err["p90_interp"],
        "drift_rel_err_per_pzt": per.tolist(),
        "drift_norm_rel_err": float(np.linalg.norm((a - b)[used]) / np.linalg.norm(b[used])),
        "spread_rel_err": float(np.nanmean(spread)),
        "lag_profile_rel_err": float(np.linalg.norm(np.nan_to_num(prof_s - prof_r))
                                     / np.linalg.norm(np.nan_to_num(prof_r))),
    }


# ----------------------------------------------------------------------------- replay
def drives_of(log: BenchLog, n_pzt: int = N_PZT) -> np.ndarray:
    """(N, n_pzt, 2) drive per frame: (frequency, Vpp) on the commanded PZT, zeros elsewhere."""
    drives = np.zeros((len(log), n_pzt, 2))
    rows = np.flatnonzero((log.piezo >= 1) & (log.piezo <= n_pzt))
    drives[rows, log.piezo[rows] - 1, 0] = log.freq[rows]
    drives[rows, log.piezo[rows] - 1, 1] = log.vpp[rows]
    return drives


def _free_start(layout: Layout, x: float, y: float) -> tuple[float, float]:
    """The logged start, or the nearest pixel with clearance >= 1 px where the logged
    centroid lies on (or in) a wall of the mask (about 1% of the rows)."""
    h, w = layout.mask.shape
    ix, iy = min(max(int(round(x)), 0), w - 1), min(max(int(round(y)), 0), h - 1)
    if layout.clearance[iy, ix] >= 1.0:
        return float(x), float(y)
    cache = layout.__dict__.setdefault("_calibration_nearest_free", {})
    if "idx" not in cache:
        from scipy import ndimage as ndi

        cache["idx"] = ndi.distance_transform_edt(layout.clearance < 1.0,
                                                  return_distances=False, return_indices=True)
    idx = cache["idx"]
    return float(idx[1][iy, ix]), float(idx[0][iy, ix])


def replay(log: BenchLog, layout: Layout, cfg: PhysicsConfig, seed: int = 0,
           drives: np.ndarray | None = None, follow_blob: bool = True
           ) -> tuple[np.ndarray, np.ndarray]:
    """Simulated positions (float px) for the logged action sequence.

    Each episode starts at the logged start position (moved to the nearest free pixel if
    the logged centroid lies on a wall of the mask); row ``t``'s drive is applied by the
    step from row ``t`` to ``t+1``. The bench's swarm carries on across a reset with the
    commands still in flight, so with latency the pending queue of each episode is filled
    with the previous rows' drives (none before the first row). One seeded generator drives
    the whole replay.

    Swarm size: with ``follow_blob`` (default) the swarm's radius on each frame is the
    logged blob's, ``sqrt(blue_area / pi)`` px (x ``um_per_px``), instead of the
    simulator's own shrink/aggregation: the replay is about motion, and the real swarm's
    size is known frame by frame. The real swarm is soft and flattens against a wall (46%
    of the logged centroids are closer to a wall than the blob radius), so the radius used
    on a frame is capped at the clearance of the current simulated position: a swarm is
    never left overlapping a wall when its logged size grows, and it does not get closer to
    a wall than its blob radius allows. The push scales with that radius (``R /
    radius_ref``). ``follow_blob=False`` lets the simulator's radius evolve freely from
    ``cfg.radius_um``.
    """
    phys = SwarmPhysics(layout, cfg)
    rng = np.random.default_rng(seed)
    drives = drives_of(log, cfg.n_pzt) if drives is None else drives
    n = len(log)
    xs = np.empty(n)
    ys = np.empty(n)
    lat = cfg.latency_frames
    um = layout.um_per_px
    blob_um = (blob_radius_px(log, cfg, um) * um).tolist() if follow_blob else None
    clearance = phys._clearance  # the simulator's own bilinear clearance (px)
    starts = np.flatnonzero(log.start)
    ends = np.r_[starts[1:], n]
    for s, e in zip(starts, ends, strict=True):
        x0, y0 = _free_start(layout, float(log.x[s]), float(log.y[s]))
        state = phys.reset(x0, y0, rng)
        if lat:
            state.pending = [drives[k].copy() for k in range(max(0, s - lat), s)]
        xs[s], ys[s] = state.x, state.y
        for t in range(s, e - 1):
            if blob_um is not None:
                state.radius_um = min(blob_um[t], clearance(state.x, state.y) * um)
            phys.step(state, drives[t])
            xs[t + 1], ys[t + 1] = state.x, state.y
    return xs, ys


def sim_statistics(log: BenchLog, layout: Layout, cfg: PhysicsConfig, seed: int = 0,
                   drives: np.ndarray | None = None, positions: tuple | None = None) -> dict:
    """:func:`motion_statistics` of :func:`replay` (positions rounded to integer px), with the
    open-channel drift (:func:`open_channel` of the simulated positions, logged blob radius,
    exactly as for the real log). ``positions`` reuses an existing replay."""
    xs, ys = replay(log, layout, cfg, seed, drives) if positions is None else positions
    r = blob_radius_px(log, cfg, layout.um_per_px)
    return motion_statistics(xs, ys, log.piezo, log.start, n_pzt=cfg.n_pzt,
                             open_frames=open_channel(layout, xs, ys, r))


# ----------------------------------------------------------------------------- fit
def command_factor(log: BenchLog, cfg: PhysicsConfig, lag: int = DRIFT_LAG) -> np.ndarray:
    """Mean open-space drive factor ``(Vpp/vpp_ref)^2 S(f)`` per PZT over the frames that
    :func:`motion_statistics` attributes to it at ``lag`` (the factor the gain is scaled by)."""
    resp = {f: float(resonance_response(f, cfg)) for f in np.unique(np.round(log.freq, -3))}
    k = np.array([resp[f] for f in np.round(log.freq, -3)]) * (log.vpp / cfg.vpp_ref) ** 2
    episode = np.cumsum(log.start)
    t = np.arange(len(log) - 1)
    c = t - lag
    valid = (episode[1:] == episode[:-1]) & (c >= 0)
    valid[valid] &= episode[c[valid]] == episode[t[valid]]
    out = np.ones(cfg.n_pzt)
    for i in range(cfg.n_pzt):
        sel = valid & (log.piezo[np.clip(c, 0, None)] == i + 1)
        if sel.any():
            out[i] = k[np.clip(c, 0, None)][sel].mean()
    return out


def fit_gains(log: BenchLog, layout: Layout, cfg: PhysicsConfig, real: dict,
              iterations: int = 4, seed: int = 0, drives: np.ndarray | None = None,
              verbose: bool = True, key: str = "drift_open") -> tuple[PhysicsConfig, dict, list]:
    """Fixed-point fit of the per-PZT gains and the bias to the real drift ``key``.

    ``key`` is ``"drift_open"`` (default: the drift at ``DRIFT_LAG`` over frames in open
    channel, :func:`open_channel`, where walls neither block nor slow the swarm, so the
    gains are the open-channel speeds) or ``"drift"`` (all frames). The simulated drift of
    PZT *i* is about ``a V_i / (fps um_per_px)`` with ``V_i = k_i g_i + b`` (um/s; ``k_i``
    the mean command factor ``(Vpp/vpp_ref)^2 S(f)``, ``a`` the attenuation by latency,
    command switching and the swarm size, measured on each iteration). Each iteration
    moves ``V_i`` by the drift error, ``V_i += fps um_per_px e_i / a``, then splits it: the
    bias is the mean over the PZTs, ``b = mean_i V_i``, and ``g_i = (V_i - b) / k_i``.
    A PZT is on in every logged frame, so only this split is identifiable: the
    drive-weighted gains sum to zero (as the octagon's ideal directions do) and the bias
    takes the common part. Each ``|V_i|`` is capped at ``SPEED_CAP`` times the fastest
    real drift of ``key`` (in um/s): on the chip some pushes (down, up-left) are mostly
    blocked by walls in the replay, and without the cap the fit would pump their gains to
    thousands of um/s to win back a little drift.
    """
    k = command_factor(log, cfg)
    scale = cfg.fps * layout.um_per_px
    gain = np.asarray(cfg.gain_um_s, dtype=np.float64).copy()
    bias = np.asarray(cfg.bias_um_s, dtype=np.float64).copy()
    history = []
    sim = None
    for it in range(iterations + 1):
        cfg = cfg.with_updates(gain_um_s=tuple(map(tuple, np.round(gain, 1))),
                               bias_um_s=tuple(np.round(bias, 1)))
        sim = sim_statistics(log, layout, cfg, seed, drives)
        err = np.nan_to_num(real[key] - sim[key])
        rel = relative_errors(sim, real)
        history.append({"iteration": it, "drift_rel_err": rel["drift_rel_err"],
                        "drift_open_rel_err": rel.get("drift_open_rel_err"),
                        "median": sim["displacement"]["median_interp"],
                        "p90": sim["displacement"]["p90_interp"]})
        if verbose:
            print(f"    gains it {it}: drift_rel_err {rel['drift_rel_err']:.3f}, open "
                  f"{rel.get('drift_open_rel_err', float('nan')):.3f}", flush=True)
        if it == iterations:
            break
        v = k[:, None] * gain + bias
        expected = v / scale
        a = float((np.nan_to_num(sim[key]) * expected).sum() / max((expected ** 2).sum(), 1e-12))
        a = float(np.clip(a, 0.2, 1.5))
        v = v + scale * err / a
        # Where walls block a PZT's push (more gain buys no drift, only bigger blocked
        # jumps), cap its speed at SPEED_CAP x the fastest real open-channel drift.
        cap = SPEED_CAP * scale * float(np.nanmax(np.linalg.norm(real[key], axis=1)))
        norm = np.linalg.norm(v, axis=1, keepdims=True)
        v = v * np.minimum(1.0, cap / np.maximum(norm, 1e-9))
        bias = v.mean(0)
        gain = (v - bias) / k[:, None]
    return cfg, sim, history


def _noise_loss(sim: dict, real: dict) -> float:
    """Distance of the displacement distributions: the CDF at 0 ... 20 px (weighted where
    the median lies), a penalty when the plain median differs (integer-pixel steps), the
    p90 (interpolated), mean and p99."""
    s, r = sim["displacement"], real["displacement"]
    cdf = sum(w * (s["cdf"][k] - r["cdf"][k]) ** 2 for k, w in
              (("0", 1), ("1", 2), ("1.414", 2), ("2", 1), ("3", 1), ("5", 1), ("10", 1),
               ("20", 1)))
    return (20 * cdf + 0.05 * (s["median"] != r["median"])
            + (s["p90_interp"] / r["p90_interp"] - 1) ** 2
            + 0.25 * (s["mean"] / r["mean"] - 1) ** 2
            + 0.1 * (s["p99"] / r["p99"] - 1) ** 2)


def fit(log: BenchLog, layout: Layout, base: PhysicsConfig, real: dict, quick: bool = False,
        seed: int = 0) -> tuple[PhysicsConfig, dict]:
    """Fit gains, bias, burst shape, noise scale and dof, and latency; returns the config
    and a record of the searches.

    1. For each candidate latency, fit the gains (:func:`fit_gains`, open-channel drift)
       and score the drift lag profile; keep the latency with the smallest
       ``lag_profile_rel_err``.
    2. Alternate: a grid over (burst_shape, noise_um, noise_dof) with the gains fixed,
       scored on the displacement distribution (:func:`_noise_loss`); then refit the gains.
       The first round is coarse and absolute, the second a finer grid around the best.
    """
    drives = drives_of(log, base.n_pzt)
    it = 2 if quick else 3
    record: dict = {"latency_search": [], "noise_search": []}
    cfg = base
    lat_candidates = (3, 4, 5) if quick else (2, 3, 4, 5, 6)
    best = None
    for lat in lat_candidates:
        c, sim, _ = fit_gains(log, layout, cfg.with_updates(latency_frames=lat), real,
                              iterations=it, seed=seed, drives=drives, verbose=False)
        rel = relative_errors(sim, real)
        score = rel["lag_profile_rel_err"]
        record["latency_search"].append({"latency_frames": lat, "lag_profile_rel_err": score,
                                         "drift_rel_err": rel["drift_rel_err"]})
        print(f"  latency {lat}: lag profile err {score:.3f}, drift err "
              f"{rel['drift_rel_err']:.3f}", flush=True)
        if best is None or score < best[0]:
            best = (score, c)
    cfg = best[1]
    rounds = 1 if quick else 2
    for rnd in range(rounds):
        if rnd == 0:  # coarse, absolute
            bursts = (0.3, 0.6) if quick else (0.2, 0.35, 0.5, 0.7, 1.0)
            scales = np.array([0.3, 0.6]) if quick else np.array([0.25, 0.35, 0.5, 0.7, 1.0])
            dofs = (1.0, 1.5) if quick else (1.0, 1.3, 1.8)
        else:  # fine, around the best
            bursts = tuple(round(cfg.burst_shape * f, 3) for f in (0.85, 1.0, 1.18))
            scales = cfg.noise_um * np.array([0.85, 1.0, 1.18])
            dofs = tuple(round(cfg.noise_dof * f, 2) for f in (0.88, 1.0, 1.14))
        best = None
        for burst in bursts:
            for dof in dofs:
                for sc in scales:
                    c = cfg.with_updates(noise_um=round(float(sc), 3), noise_dof=dof,
                                         burst_shape=burst)
                    sim = sim_statistics(log, layout, c, seed, drives)
                    loss = _noise_loss(sim, real)
                    record["noise_search"].append({"round": rnd, "burst_shape": burst,
                                                   "noise_um": c.noise_um, "noise_dof": dof,
                                                   "loss": loss})
                    if best is None or loss < best[0]:
                        best = (loss, c)
        cfg = best[1]
        print(f"  noise round {rnd}: burst_shape {cfg.burst_shape}, noise_um {cfg.noise_um}, "
              f"dof {cfg.noise_dof}, loss {best[0]:.4f}", flush=True)
        cfg, _, hist = fit_gains(log, layout, cfg, real, iterations=it, seed=seed,
                                 drives=drives, verbose=False)
        record.setdefault("gain_history", []).append(hist)
    return cfg, record


def open_channel_speed(cfg: PhysicsConfig) -> np.ndarray:
    """(n_pzt,) open-channel drift speed (um/s) of each PZT at the reference drive, bias
    included, for a swarm of ``radius_ref_um``: ``|g_i + b|``."""
    return np.linalg.norm(np.asarray(cfg.gain_um_s) + np.asarray(cfg.bias_um_s), axis=1)


# ----------------------------------------------------------------------------- report
def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def _vec(v, spec: str) -> str:
    return f"({v[0]:{spec}},{v[1]:{spec}})"


def table(stats: dict[str, dict]) -> str:
    """Side-by-side text table of the statistics (columns: the keys of ``stats``)."""
    names = list(stats)
    lines = [f"{'statistic':<28}" + "".join(f"{n:>16}" for n in names)]
    for key in ("median", "p90", "mean", "p99", "zero_frac", "median_interp", "p90_interp"):
        lines.append(f"{'displacement ' + key:<28}" +
                     "".join(f"{stats[n]['displacement'][key]:>16.3f}" for n in names))
    for i, pzt in enumerate(PZT_NAMES):
        lines.append(f"{'drift ' + pzt:<28}" + "".join(
            f"{_vec(stats[n]['drift'][i], '+.2f'):>16}" for n in names))
    for i, pzt in enumerate(PZT_NAMES):
        lines.append(f"{'spread ' + pzt:<28}" + "".join(
            f"{_vec(stats[n]['spread'][i], '.2f'):>16}" for n in names))
    lines.append(f"{'mean motion':<28}" + "".join(
        f"{_vec(stats[n]['mean_motion'], '+.2f'):>16}" for n in names))
    return "\n".join(lines)


def plot(stats: dict[str, dict], mags: dict[str, np.ndarray], path: Path) -> None:
    """Displacement histogram and CDF, drift vectors per PZT and the drift lag profile."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"real": "k", "fitted sim": "tab:blue", "lab-sim": "tab:orange"}
    fig, ax = plt.subplots(2, 2, figsize=(12, 10))
    bins = np.arange(0, 41, 1.0) - 0.5
    for name, m in mags.items():
        ax[0, 0].hist(np.clip(m, 0, 40), bins=bins, histtype="step", density=True,
                      color=colours.get(name), label=name, lw=1.5)
        v = np.sort(m)
        ax[0, 1].plot(v, np.arange(1, len(v) + 1) / len(v), color=colours.get(name),
                      label=name, drawstyle="steps-post")
    ax[0, 0].set(xlabel="per-frame displacement (px)", ylabel="density", yscale="log",
                 title="displacement histogram (within episodes)")
    ax[0, 1].set(xlabel="per-frame displacement (px)", ylabel="CDF", xscale="symlog",
                 title="displacement CDF")
    for a in ax[0]:
        a.legend()
    a = ax[1, 0]
    for name, st in stats.items():
        d = st["drift"]
        a.quiver(BENCH_DIRECTIONS[:, 0] * 6, BENCH_DIRECTIONS[:, 1] * 6, d[:, 0], d[:, 1],
                 angles="xy", scale_units="xy", scale=1, color=colours.get(name), label=name,
                 width=0.006)
    for i, pzt in enumerate(PZT_NAMES):
        a.annotate(pzt, BENCH_DIRECTIONS[i] * 6, fontsize=8, ha="center")
    a.set(xlim=(-14, 14), ylim=(14, -14), aspect="equal",
          title=f"drift per PZT at lag {DRIFT_LAG} (px/frame; +y down)")
    a.legend(loc="lower left")
    a = ax[1, 1]
    for name, st in stats.items():
        lags = sorted(st["along_by_lag"])
        a.plot(lags, [np.mean(st["along_by_lag"][k]) for k in lags], "o-",
               color=colours.get(name), label=name)
    a.set(xlabel="lag between command and displacement (frames)",
          ylabel="mean drift along the PZT direction (px/frame)", title="drift lag profile")
    a.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def cfg_params(cfg: PhysicsConfig) -> dict:
    return {"BENCH_GAIN_UM_S": [list(g) for g in cfg.gain_um_s],
            "BENCH_BIAS_UM_S": list(cfg.bias_um_s), "noise_um": cfg.noise_um,
            "noise_dof": cfg.noise_dof, "noise_clip_um": cfg.noise_clip_um,
            "latency_frames": cfg.latency_frames, "burst_shape": cfg.burst_shape,
            "open_channel_speed_um_s": [round(float(v), 1) for v in open_channel_speed(cfg)]}


HEADLINE_KEYS = ("displacement_median_rel_err", "displacement_p90_rel_err", "drift_rel_err")


def headline_of(e: dict) -> dict:
    """The headline: ``displacement_median_rel_err`` is the smoothed (mid-step CDF) median's
    error, because the plain median of integer-pixel moves sits on a knife edge (the real
    CDF crosses 0.5 just above 1.41 px); the plain median's error is reported beside it as
    ``displacement_median_raw_rel_err``. p90 is the plain percentile."""
    return {"displacement_median_rel_err": round(e["displacement_median_interp_rel_err"], 4),
            "displacement_p90_rel_err": round(e["displacement_p90_rel_err"], 4),
            "drift_rel_err": round(e["drift_rel_err"], 4),
            "displacement_median_raw_rel_err": round(e["displacement_median_rel_err"], 4),
            "drift_open_rel_err": round(e.get("drift_open_rel_err", float("nan")), 4)}


def main(argv: list[str] | None = None) -> int:
    p = parser(NAME, __doc__.split("\n")[0])
    p.add_argument("--logs", type=Path, default=DEFAULT_LOGS, help="folder of bench CSV logs")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-fit", action="store_true",
                   help="only evaluate the current defaults (no fitting)")
    args = p.parse_args(argv)
    if argv is not None:  # write_result records sys.argv as the command
        sys.argv = [sys.argv[0], *argv]
    t0 = time.time()
    try:
        log = load_logs(args.logs, max_rows=2500 if args.quick else None)
        layout = load_chip(args.logs)
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"{len(log)} frames, {int(log.start.sum())} episodes from {', '.join(log.files)}; "
          f"chip {CHIP_NAME} at {layout.um_per_px} um/px")
    real = log_statistics(log, layout)
    defaults = PhysicsConfig()
    if args.no_fit:
        fitted, record = defaults, {}
    else:
        print("fitting ...", flush=True)
        fitted, record = fit(log, layout, defaults, real, quick=args.quick, seed=args.seed)
    eval_seed = args.seed + 1  # evaluate on a fresh noise stream, not the one fitted on
    xs, ys = replay(log, layout, fitted, eval_seed)
    sim = sim_statistics(log, layout, fitted, positions=(xs, ys))
    default_sim = sim if args.no_fit else sim_statistics(log, layout, defaults, eval_seed)
    lx, ly = replay(log, layout, PhysicsConfig.lab_sim(), eval_seed)
    lab = sim_statistics(log, layout, PhysicsConfig.lab_sim(), positions=(lx, ly))
    stats = {"real": real, "fitted sim": sim, "lab-sim": lab}
    errors = {"fitted sim": relative_errors(sim, real), "lab-sim": relative_errors(lab, real),
              "current defaults": relative_errors(default_sim, real)}
    print(table(stats))
    print(f"\n{'relative error':<36}" + "".join(f"{n:>18}" for n in errors))
    for key in ("displacement_median_interp_rel_err", "displacement_median_rel_err",
                "displacement_p90_rel_err", "drift_rel_err", "drift_open_rel_err",
                "displacement_mean_rel_err", "displacement_p99_rel_err", "spread_rel_err",
                "lag_profile_rel_err"):
        print(f"{key:<36}" + "".join(f"{errors[n][key]:>18.3f}" for n in errors))
    speed = open_channel_speed(fitted)
    print("open-channel speed at the reference drive (um/s): " + ", ".join(
        f"{n} {v:.0f}" for n, v in zip(PZT_NAMES, speed, strict=True)))

    def mags(st_x, st_y):
        x, y = np.rint(st_x), np.rint(st_y)
        ep = np.cumsum(log.start)
        ok = ep[1:] == ep[:-1]
        return np.hypot(np.diff(x), np.diff(y))[ok]

    from common import out_path

    png = out_path(NAME, args).with_suffix(".png")
    png.parent.mkdir(parents=True, exist_ok=True)
    plot(stats, {"real": mags(log.x, log.y), "fitted sim": mags(xs, ys),
                 "lab-sim": mags(lx, ly)}, png)
    headline = headline_of(errors["fitted sim"])
    detail = {
        "targets": {k: TARGET for k in HEADLINE_KEYS},
        "passed": all(headline[k] < TARGET for k in HEADLINE_KEYS),
        "definitions": {
            "displacement": "|p[t+1]-p[t]| (bench px, integer positions) within episodes",
            "displacement_median_rel_err": "headline: relative error of the smoothed median "
                                           "(mid-step CDF interpolation); the plain median's "
                                           "is displacement_median_raw_rel_err",
            "drift": f"mean p[t+1]-p[t] over frames whose command at t-{DRIFT_LAG} "
                     "(same episode) was the PZT, px/frame",
            "drift_open": f"the same over frames whose p[t] has clearance >= blob radius + "
                          f"{OPEN_MARGIN_PX} px (real: logged positions; sim: simulated "
                          "positions; logged blob radius for both); the gains are fitted to it",
            "drift_rel_err": "mean over PZTs of |drift_sim - drift_real| / |drift_real|",
            "swarm_radius": "replay radius follows the logged blob, sqrt(blue_area/pi) px x "
                            "um_per_px, capped at the clearance of the simulated position",
            "open_channel_speed_um_s": "|gain_i + bias| at the reference drive (Vpp = "
                                       "vpp_ref, f = freq_ref_hz) for a radius_ref_um swarm",
            "evaluation_seed": eval_seed,
        },
        "fitted_parameters": cfg_params(fitted),
        "previous_defaults": cfg_params(defaults),
        "relative_errors": errors,
        "statistics": stats,
        "fit": record,
        "data": {"files": list(log.files), "frames": len(log),
                 "episodes": int(log.start.sum()), "chip": CHIP_NAME,
                 "um_per_px": layout.um_per_px, "quick": args.quick},
        "fitted_config": asdict(fitted),
        "plot": str(png.relative_to(ROOT) if png.is_relative_to(ROOT) else png),
    }
    write_result(NAME, args, headline, _jsonable(detail), t0)
    print(f"targets < {TARGET} on {', '.join(HEADLINE_KEYS)}: "
          f"{'passed' if detail['passed'] else 'NOT passed'}; plot {png}; "
          f"{time.time() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
