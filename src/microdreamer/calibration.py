"""Calibrate the swarm simulator to real bench logs: shared physics plus per-session factors.

A lab records a few minutes of PZT sweeps on its bench (one CSV row per camera frame, the
format of the paper's code release). This module reads such logs, computes the motion
statistics that define "the simulator moves like the bench" (:func:`motion_statistics`,
the one function used for the real and the simulated motion alike), replays the logged
actions through :class:`~microdreamer.physics.SwarmPhysics` (:func:`replay`) and fits:

* the shared physics (:func:`fit_shared`): per-PZT gains and bias, noise tail, bursts,
  latency; the same on every bench session;
* per-session factors on top of it (:class:`SessionFactors`, :func:`fit_session`): the
  bench is not the same from one run to the next (the lab's three runs of 2024-04-24 move
  the swarm 0.6-1.1x as fast as each other on the same commands, and threefold apart at
  2.0 MHz). The factors are an overall drive efficiency, the bubbles' resonance (a bubble
  size that moves where the push depends on the frequency), per-PZT efficiencies around
  the shared gains, the noise scale and the burst shape (which sets the share of frames
  without motion; not fitted by default, see ``DEFAULT_FACTORS``); how each maps onto
  :class:`~microdreamer.physics.PhysicsConfig` is defined once, in
  :meth:`~microdreamer.physics.Randomization.apply_factors`, so that domain randomisation
  draws exactly these factors.

:func:`explain_sessions` reports which factors explain the differences between sessions;
:func:`minutes_needed` how much of a log a session fit needs; :func:`calibrate_main` is
``microdreamer calibrate``. Physics files (:func:`write_physics_file`) are YAML with the
:class:`PhysicsConfig` fields at the top level, accepted by ``MicroRobotEnv(physics=...)``
and by the bench twin.

Log format: ``state`` (an episode starts where it does not grow), ``agent_location_x/y``
(integer px in the chip's region of interest), ``piezo`` (0 off, 1..8 = PZT 0..7 in
``BENCH_DIRECTIONS`` order), ``vpp`` (V), ``frequency`` (Hz) and optionally ``blue_area``
(px, the swarm radius is ``sqrt(blue_area / pi)``). The logs carry no usable timestamps,
so time is ``row / fps`` (one row per camera frame at ``fps``, 33 on the lab's bench).

Definitions (see :func:`motion_statistics` and :func:`relative_errors`):

* per-frame displacement ``|p[t+1] - p[t]|`` (px) between consecutive rows of one episode;
* drift of PZT *i* at lag *k*: the mean ``p[t+1] - p[t]`` over the frames whose command
  ``k`` rows earlier (same episode) was PZT *i* (the bench answers after a few frames);
* ``drift_rel_err``: mean over PZTs of ``|drift_sim_i - drift_real_i| / |drift_real_i|``.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from .layouts import Layout, LayoutError, from_mask
from .physics import (
    BENCH_DIRECTIONS,
    BENCH_UM_PER_PX,
    PhysicsConfig,
    Randomization,
    SwarmPhysics,
    resonance_response,
    vpp_factor,
)

N_PZT = 8
BENCH_FPS = 33.0              # camera frames per second on the lab's bench (one row a frame)
DRIFT_LAG = 4                 # lag (frames) of the headline drift
LAGS = tuple(range(9))        # lags of the reported drift profile
PZT_NAMES = ("down", "right", "left", "up", "down-right", "down-left", "up-right", "up-left")
CDF_AT = (0, 1, 1.414, 2, 3, 5, 10, 20)  # px: the displacement CDF is reported at these
SPEED_CAP = 2.5               # gain fit: |V_i| <= this x the fastest real drift (um/s)
OPEN_MARGIN_PX = 2.0          # "open channel": clearance >= blob radius + this margin (px)
# Relative errors divide by the real value, floored at the resolution of the data: one
# pixel for displacements (positions are integer pixels) and a quarter pixel per frame for
# a PZT's mean drift (the weakest real drift is ~0.5 px/frame). A log whose swarm hardly
# moves (median 0 px) thus gets errors in units of a pixel instead of a division by zero.
DISPLACEMENT_FLOOR_PX = 1.0
DRIFT_FLOOR_PX = 0.25
# Frequency bands of the along-drift by frequency (Hz): the lab's fixed 2.0 MHz phase, and
# the low, middle and high part of its 2.4-2.9 MHz sweeps.
FREQ_BANDS_HZ = (0.0, 2.2e6, 2.5e6, 2.7e6, np.inf)
# Drive-condition cells of the drive-law fit (:func:`fit_drive_law`): the lab's Vpp steps
# (10, 11-12, 13, 14 V) by the logged blob radius (px; the lab raised Vpp as the swarm grew).
VPP_BANDS = (0.0, 10.5, 12.5, 13.95, np.inf)
RADIUS_BANDS_PX = (0.0, 6.0, 8.0, 10.0, np.inf)
# Drive laws searched by fit_shared: (vpp_exponent, size_exponent), push ~ Vpp^p R^q.
DRIVE_LAW_GRID = ((2.0, 1.0), (1.0, 0.5), (1.0, 0.0), (0.5, 0.5), (0.5, 0.0))
REQUIRED_COLUMNS = ("state", "agent_location_x", "agent_location_y", "piezo", "vpp",
                    "frequency")
# What a session fit may move: FACTOR_NAMES in the order explain_sessions adds them.
FACTOR_NAMES = ("drive", "resonance", "noise", "burst", "pzt")
PZT_PRIOR_FRAMES = 400        # per-PZT efficiencies: frames that earn half a step
FACTOR_BOUNDS = {"drive": (0.1, 5.0), "pzt": (0.4, 2.5), "noise": (0.2, 5.0),
                 "burst": (0.2, 5.0), "resonance": (0.5, 1.8)}
# The factors fitted by default: the ones that earned their place on the lab's three runs
# (explain_sessions and the leave-one-session-out check of benchmarks/calibration.py).
# ``burst`` lowered one session's errors and raised another's (``explain`` in the
# benchmark's JSON), so it is not fitted by default. ``resonance`` is fitted jointly with
# the drive level under priors (:func:`_fit_resonance`): the sessions differ most at
# 2.0 MHz, in the tail of the bubbles' resonance, which a bubble size explains and a drive
# efficiency does not.
DEFAULT_FACTORS = ("drive", "resonance", "noise", "pzt")
# A short log (the first 20% of a sweep, about two minutes) sets only these two: fitting
# the noise scale and the per-PZT efficiencies as well, on a few hundred frames per PZT,
# made the held-out prediction worse (one comparison on the three held-out heads with the
# shared physics of an earlier benchmark run: worst drift error 0.50 with them, 0.40
# without).
SHORT_LOG_FACTORS = ("drive", "resonance")
RESONANCE_GRID = (0.5, 0.56, 0.62, 0.69, 0.77, 0.86, 0.93, 1.0, 1.08, 1.17, 1.29, 1.42, 1.57)
#: noise/burst search of fit_session: multipliers per round (each round's centre is 1)
NOISE_GRIDS = ((0.5, 0.71, 1.0, 1.41, 2.0), (0.84, 1.0, 1.19))
NOISE_GRIDS_QUICK = ((0.5, 1.0, 2.0),)
BAND_MIN_FRAMES = 150         # a frequency band enters the resonance fit with this many frames
BAND_FRAMES_PER_SAMPLE = 8    # frames per independent sample (one command is held ~8 frames)
RESONANCE_PRIOR = 0.3         # prior spread (log) of the bubble size between sessions
DRIVE_PRIOR = 0.2             # prior spread (log) of the drive efficiency between sessions
DRIFT_ELASTICITY = 0.8        # d ln(simulated drift) / d ln(drive), typical (walls block)


def uninformed_physics(n_pzt: int = 8) -> PhysicsConfig:
    """The physics before any of the lab's logs: the start of a leave-one-session-out fold.

    The package's defaults are fitted on every session of the lab's, the held-out one too,
    and the shared fit refines from its start (fixed-point gains, factors moved into the
    shared physics), so a fold started there would carry the held-out session in. This
    start knows none of them: the PZTs' ideal directions at the lab simulator's 200 um/s,
    no bias, bubbles of the textbook 1.3 um radius (Minnaert f0 ~ 2.5 MHz, PHYSICS.md) and
    a Student-t noise of 0.3 um with one degree of freedom. The drive law, the gains and
    bias, the noise scale and tail are fitted in the fold; the latency (5 frames) and the
    burst shape (0.7) are the model's, not refitted.
    """
    return PhysicsConfig(n_pzt=n_pzt, gain_um_s=PhysicsConfig.lab_sim(n_pzt=n_pzt).gain_um_s,
                         bias_um_s=(0.0, 0.0), bubble_radius_um=1.3, noise_um=0.3,
                         noise_dof=1.0)


class CalibrationError(ValueError):
    """A log, chip or setting the calibration cannot use, with the reason and the fix."""


# ----------------------------------------------------------------------------- data
@dataclass
class BenchLog:
    """One bench session's logged frames: integer positions, commands, episode starts."""

    x: np.ndarray          # (N,) int, px
    y: np.ndarray          # (N,) int, px
    piezo: np.ndarray      # (N,) int, 0 = off, 1..8 = PZT 0..7
    vpp: np.ndarray        # (N,) float, V
    freq: np.ndarray       # (N,) float, Hz
    start: np.ndarray      # (N,) bool, True on the first row of an episode
    radius_px: np.ndarray | None = None  # (N,) float, blob radius sqrt(blue_area / pi), px
    files: tuple = ()
    fps: float = BENCH_FPS

    def __len__(self) -> int:
        return len(self.x)

    @property
    def name(self) -> str:
        """A label: the file name(s) without the extension."""
        return "+".join(Path(f).stem for f in self.files) or "log"

    @property
    def minutes(self) -> float:
        """Duration at ``fps`` (the logs carry no timestamps)."""
        return len(self) / self.fps / 60.0

    def subset(self, rows: np.ndarray | slice) -> BenchLog:
        """Rows ``rows`` as a log of their own (its first row starts an episode)."""
        sub = BenchLog(self.x[rows], self.y[rows], self.piezo[rows], self.vpp[rows],
                       self.freq[rows], self.start[rows].copy(),
                       None if self.radius_px is None else self.radius_px[rows], self.files,
                       self.fps)
        if len(sub):
            sub.start[0] = True
        return sub

    def split(self, fraction: float | None = None, minutes: float | None = None
              ) -> tuple[BenchLog, BenchLog]:
        """(head, rest): the first ``fraction`` of the rows (or ``minutes``) and the others."""
        if minutes is not None:
            n = int(round(minutes * 60 * self.fps))
        elif fraction is not None:
            n = int(round(fraction * len(self)))
        else:
            raise ValueError("split: give fraction or minutes")
        n = min(max(n, 0), len(self))
        return self.subset(slice(0, n)), self.subset(slice(n, None))

    def episode_split(self, every: int = 5) -> tuple[BenchLog, BenchLog]:
        """(every ``every``-th episode, the others): a split that samples the whole
        session instead of its beginning."""
        episode = np.cumsum(self.start) - 1
        pick = episode % every == 0
        return self.subset(np.flatnonzero(pick)), self.subset(np.flatnonzero(~pick))


def episode_starts(state: np.ndarray) -> np.ndarray:
    """True on the first row of each episode: row 0 and wherever ``state`` does not grow."""
    state = np.asarray(state)
    return np.r_[True, state[1:] <= state[:-1]] if len(state) else np.zeros(0, bool)


def concat(logs: Sequence[BenchLog]) -> BenchLog:
    """Several logs as one (each keeps its episode starts; the first row of each starts one)."""
    if not logs:
        raise CalibrationError("no bench logs given")
    cat = np.concatenate
    starts = []
    for log in logs:
        s = log.start.copy()
        if len(s):
            s[0] = True
        starts.append(s)
    radius = (cat([log.radius_px for log in logs])
              if all(log.radius_px is not None for log in logs) else None)
    return BenchLog(cat([log.x for log in logs]), cat([log.y for log in logs]),
                    cat([log.piezo for log in logs]), cat([log.vpp for log in logs]),
                    cat([log.freq for log in logs]), cat(starts), radius,
                    tuple(f for log in logs for f in log.files), logs[0].fps)


def read_log(path: str | Path, max_rows: int | None = None, fps: float = BENCH_FPS,
             n_pzt: int = N_PZT) -> BenchLog:
    """Read one bench CSV log (one session).

    ``max_rows`` keeps the first rows (a quick subset). Raises :class:`CalibrationError`
    naming the problem: a missing file, an empty file, a header without frames, missing
    columns (named), non-numeric values, or PZT numbers outside ``0..n_pzt``.
    """
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"bench log '{path}' does not exist")
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if not header or not any(h.strip() for h in header):
            raise CalibrationError(f"bench log '{path}' is empty: expected a CSV header row "
                                   f"with the columns {list(REQUIRED_COLUMNS)}")
        rows = list(itertools.islice(reader, max_rows))
    header = [h.strip() for h in header]
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise CalibrationError(f"bench log '{path}' lacks the column(s) {missing} (it has "
                               f"{header}); a bench log needs {list(REQUIRED_COLUMNS)}")
    rows = [r for r in rows if r and any(v.strip() for v in r)]
    if not rows:
        raise CalibrationError(f"bench log '{path}' has a header but no frames")
    wanted = [*REQUIRED_COLUMNS, *(["blue_area"] if "blue_area" in header else [])]
    table = {}
    for name in wanted:
        i = header.index(name)
        try:
            table[name] = np.array([float(r[i]) for r in rows], dtype=np.float64)
        except IndexError:
            row = next(k for k, r in enumerate(rows) if len(r) <= i)
            raise CalibrationError(f"bench log '{path}': data row {row + 1} has no value for "
                                   f"column '{name}' ({len(rows[row])} fields)") from None
        except ValueError:
            row = next(k for k, r in enumerate(rows) if not _is_number(r[i]))
            raise CalibrationError(f"bench log '{path}': column '{name}' has the non-numeric "
                                   f"value {rows[row][i]!r} on data row {row + 1}") from None
        if not np.isfinite(table[name]).all():
            row = int(np.flatnonzero(~np.isfinite(table[name]))[0])
            raise CalibrationError(f"bench log '{path}': column '{name}' is not finite on data "
                                   f"row {row + 1} (a frame where the tracker lost the swarm? "
                                   "drop those rows)")
    piezo = table["piezo"].astype(np.int64)
    bad = (piezo < 0) | (piezo > n_pzt)
    if bad.any():
        raise CalibrationError(f"bench log '{path}': piezo must be 0 (off) or 1..{n_pzt}, got "
                               f"{sorted(set(piezo[bad].tolist()))[:5]}")
    radius = (np.sqrt(np.clip(table["blue_area"], 1, None) / np.pi)
              if "blue_area" in table else None)
    return BenchLog(x=table["agent_location_x"].astype(np.int64),
                    y=table["agent_location_y"].astype(np.int64), piezo=piezo,
                    vpp=table["vpp"], freq=table["frequency"],
                    start=episode_starts(table["state"]), radius_px=radius,
                    files=(path.name,), fps=fps)


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def session_files(paths: Sequence[str | Path]) -> list[Path]:
    """The CSV files named by ``paths``: a file is itself, a folder its ``*.csv`` (sorted)."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(p.glob("*.csv"))
            if not found:
                raise CalibrationError(f"no *.csv bench logs in the folder '{p}'")
            out.extend(found)
        elif p.is_file():
            out.append(p)
        else:
            raise CalibrationError(f"bench log '{p}' does not exist (give CSV files or folders "
                                   "of them)")
    if not out:
        raise CalibrationError("no bench logs given")
    return out


def load_sessions(paths: Sequence[str | Path], max_rows: int | None = None,
                  fps: float = BENCH_FPS) -> list[BenchLog]:
    """One :class:`BenchLog` per CSV file in ``paths`` (files or folders): each file is one
    bench session."""
    return [read_log(f, max_rows, fps) for f in session_files(paths)]


def load_chip(path: str | Path, um_per_px: float = BENCH_UM_PER_PX) -> Layout:
    """The chip mask at full resolution (the logs' pixels are the mask's pixels)."""
    try:
        return from_mask(path, um_per_px=um_per_px, max_side_px=None)
    except LayoutError as err:
        raise CalibrationError(f"chip mask: {err}") from None


def check_log_on_chip(log: BenchLog, layout: Layout, max_wall_frac: float = 0.25) -> None:
    """Raise :class:`CalibrationError` when the log cannot be from this chip: positions
    outside the mask, or more than ``max_wall_frac`` of them on walls (on the lab's logs
    about 1% of the tracked centroids lie on a wall pixel)."""
    h, w = layout.mask.shape
    if not len(log):
        raise CalibrationError(f"bench log {log.name} has no frames")
    x_hi, y_hi = int(log.x.max()), int(log.y.max())
    x_lo, y_lo = int(log.x.min()), int(log.y.min())
    if x_lo < 0 or y_lo < 0 or x_hi >= w or y_hi >= h:
        raise CalibrationError(
            f"bench log {log.name}: positions span x {x_lo}..{x_hi}, y {y_lo}..{y_hi} px but "
            f"the chip mask '{layout.name}' is {w}x{h} px: the log is from another chip or "
            "region of interest; pass the matching --chip mask (same pixels as the camera's "
            "region of interest)")
    on_wall = float((layout.clearance[log.y, log.x] < 1.0).mean())
    if on_wall > max_wall_frac:
        raise CalibrationError(
            f"bench log {log.name}: {on_wall:.0%} of the tracked positions lie on walls of the "
            f"chip mask '{layout.name}': the log does not match this chip (another chip, a "
            "shifted or scaled region of interest, or an inverted mask: free space is white)")


# ----------------------------------------------------------------------------- statistics
def _interp_quantile(values: np.ndarray, q: float) -> float:
    """Quantile of a discrete sample with a piecewise-linear mid-step CDF.

    Integer-pixel displacements take few values (0, 1, 1.41, 2, ...), so the plain median
    jumps between them; this variant moves smoothly with the distribution (used for
    fitting and reported beside the plain quantiles).
    """
    v, c = np.unique(np.round(values, 6), return_counts=True)
    if len(v) == 1:
        return float(v[0])
    cdf = np.cumsum(c) / c.sum()
    mid = cdf - c / c.sum() / 2
    return float(np.interp(q, mid, v))


def motion_statistics(x: np.ndarray, y: np.ndarray, piezo: np.ndarray, start: np.ndarray,
                      n_pzt: int = N_PZT, lags: tuple = LAGS,
                      drift_lag: int = DRIFT_LAG, open_frames: np.ndarray | None = None,
                      freq: np.ndarray | None = None, vpp: np.ndarray | None = None,
                      radius_px: np.ndarray | None = None) -> dict:
    """Motion statistics of a tracked trajectory, the same for real logs and simulator.

    Positions are rounded to integer pixels first (as the bench's tracker reports them).
    Displacements ``d[t] = p[t+1] - p[t]`` are taken only within an episode (``start[t+1]``
    False). ``piezo`` is 0 (off) or 1..n_pzt.

    Returns a dict with:

    * ``displacement``: n, mean, median, p90, p99 of ``|d|`` (px/frame), the fraction of
      zero moves, ``median_interp``/``p90_interp`` (:func:`_interp_quantile`) and ``cdf``:
      the fraction of ``|d| <= v`` for ``v`` in ``CDF_AT``; ``{"n": 0}`` without moves;
    * ``drift``: (n_pzt, 2) mean ``d[t]`` over frames with ``piezo[t - drift_lag] == i+1``
      (the command ``drift_lag`` rows earlier, same episode), px/frame (NaN for a PZT
      never commanded); ``spread``: the per-axis std of those ``d[t]``; ``count``: frames
      per PZT;
    * ``drift_by_lag``: {lag: (n_pzt, 2)} for every lag in ``lags``, and
      ``along_by_lag``: the drift projected on each PZT's ideal direction;
    * ``mean_motion``: mean ``d`` over all frames (the net bias of the run);
    * with ``open_frames`` ((N,) bool: row ``t`` is in open channel, see
      :func:`open_channel`): ``drift_open``/``count_open``, the drift at ``drift_lag`` over
      the frames whose start ``p[t]`` is in open channel (used to fit the gains free of wall
      blocking), and ``open_frac``;
    * with ``freq`` ((N,) Hz, the drive frequency of each row): ``along_by_band``,
      ``along_std_by_band`` and ``count_by_band``: the mean (std, frames) of the drift
      along the commanded PZT's direction at ``drift_lag`` by the frequency band
      (``FREQ_BANDS_HZ``) of that command (the resonance of the session's bubbles shows as
      motion that depends on the frequency);
    * with ``vpp`` and ``radius_px`` ((N,) V and px of each row): ``along_by_drive``,
      ``along_std_by_drive`` and ``count_by_drive``, the same by drive-condition cell
      (``VPP_BANDS`` x ``RADIUS_BANDS_PX`` of the command's row, flattened Vpp-major): how
      the push grows with the voltage and the swarm size.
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
    if freq is None and vpp is None:
        return out
    c = t - drift_lag
    valid = ok & (c >= 0)
    valid[valid] &= episode[c[valid]] == episode[t[valid]]
    cc = np.clip(c, 0, None)
    cmd = np.where(valid, piezo[cc], 0)
    unit = np.vstack([np.zeros(2), dirs])
    along = dx * unit[np.clip(cmd, 0, n_pzt), 0] + dy * unit[np.clip(cmd, 0, n_pzt), 1]
    used = valid & (cmd >= 1)

    def by_cell(cell: np.ndarray, cells: int, name: str) -> None:
        counts = np.array([int((used & (cell == b)).sum()) for b in range(cells)])
        out[f"count_by_{name}"] = counts
        out[f"along_by_{name}"] = np.array([along[used & (cell == b)].mean() if counts[b]
                                            else np.nan for b in range(cells)])
        out[f"along_std_by_{name}"] = np.array([along[used & (cell == b)].std() if counts[b]
                                                else np.nan for b in range(cells)])

    if freq is not None:
        freq = np.asarray(freq, dtype=np.float64)
        if len(freq) != n:
            raise ValueError("motion_statistics: freq must have one entry per row")
        by_cell(np.digitize(freq[cc], FREQ_BANDS_HZ[1:-1]), len(FREQ_BANDS_HZ) - 1, "band")
    if vpp is not None and radius_px is not None:
        vpp, radius_px = np.asarray(vpp, np.float64), np.asarray(radius_px, np.float64)
        if len(vpp) != n or len(radius_px) != n:
            raise ValueError("motion_statistics: vpp and radius_px need one entry per row")
        nr = len(RADIUS_BANDS_PX) - 1
        cell = (np.digitize(vpp[cc], VPP_BANDS[1:-1]) * nr
                + np.digitize(radius_px[cc], RADIUS_BANDS_PX[1:-1]))
        by_cell(cell, (len(VPP_BANDS) - 1) * nr, "drive")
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
    ``cfg.radius_um`` where the log carries no blob area."""
    if log.radius_px is None:
        return np.full(len(log), cfg.radius_um / um_per_px)
    return log.radius_px


def log_statistics(log: BenchLog, layout: Layout | None = None, **kw) -> dict:
    """:func:`motion_statistics` of a :class:`BenchLog` (with ``layout``: also the
    open-channel drift, :func:`open_channel` of the logged positions)."""
    if layout is not None:
        r = blob_radius_px(log, PhysicsConfig(), layout.um_per_px)
        kw["open_frames"] = open_channel(layout, log.x, log.y, r)
    return motion_statistics(log.x, log.y, log.piezo, log.start, freq=log.freq, vpp=log.vpp,
                             radius_px=log.radius_px, **kw)


def _rel(s: float, r: float, floor: float) -> float:
    """``|s - r| / max(|r|, floor)``: a relative error that stays defined when ``r`` is 0."""
    return abs(s - r) / max(abs(r), floor)


def relative_errors(sim: dict, real: dict) -> dict:
    """Relative errors of sim vs real statistics (the headline definitions).

    Displacement statistics: ``|sim - real| / max(real, DISPLACEMENT_FLOOR_PX)``;
    ``drift_rel_err``: mean over PZTs of ``|drift_sim_i - drift_real_i| /
    max(|drift_real_i|, DRIFT_FLOOR_PX)`` (PZTs never commanded in the data left out);
    ``drift_norm_rel_err``: ``||drift_sim - drift_real||_F / ||drift_real||_F``;
    ``spread_rel_err``: mean over PZTs and axes of the spread's relative error;
    ``lag_profile_rel_err``: the norm ratio over all lags of the drift along each PZT;
    ``zero_frac_err``: the absolute difference of the share of frames without motion.
    The floors (see ``DISPLACEMENT_FLOOR_PX``) keep every value finite, also for a log
    whose swarm does not move. Raises :class:`CalibrationError` when either side has no
    within-episode moves at all (nothing to compare).
    """
    ds, dr = sim["displacement"], real["displacement"]
    if not ds.get("n") or not dr.get("n"):
        raise CalibrationError("no within-episode moves to compare (a log of single-frame "
                               "episodes, or an empty slice)")
    err = {k: _rel(ds[k], dr[k], DISPLACEMENT_FLOOR_PX)
           for k in ("median", "p90", "mean", "p99", "median_interp", "p90_interp")}
    a, b = sim["drift"], real["drift"]
    per = (np.linalg.norm(a - b, axis=1)
           / np.maximum(np.linalg.norm(b, axis=1), DRIFT_FLOOR_PX))
    spread = np.abs(sim["spread"] - real["spread"]) / np.maximum(real["spread"],
                                                                  DRIFT_FLOOR_PX)
    used = np.isfinite(per)  # PZTs never commanded in the data are left out
    prof_s = np.stack([sim["along_by_lag"][k] for k in sorted(real["along_by_lag"])])
    prof_r = np.stack([real["along_by_lag"][k] for k in sorted(real["along_by_lag"])])
    out_open = {}
    if "drift_open" in sim and "drift_open" in real:
        po = (np.linalg.norm(sim["drift_open"] - real["drift_open"], axis=1)
              / np.maximum(np.linalg.norm(real["drift_open"], axis=1), DRIFT_FLOOR_PX))
        uo = np.isfinite(po)
        out_open = {"drift_open_rel_err": float(po[uo].mean()) if uo.any() else 0.0,
                    "drift_open_rel_err_per_pzt": po.tolist()}
    norm_b = float(np.linalg.norm(b[used])) if used.any() else 0.0
    return {**out_open,
            "displacement_median_rel_err": err["median"],
            "displacement_p90_rel_err": err["p90"],
            "drift_rel_err": float(per[used].mean()) if used.any() else 0.0,
            "displacement_mean_rel_err": err["mean"],
            "displacement_p99_rel_err": err["p99"],
            "displacement_median_interp_rel_err": err["median_interp"],
            "displacement_p90_interp_rel_err": err["p90_interp"],
            "zero_frac_err": abs(ds["zero_frac"] - dr["zero_frac"]),
            "drift_rel_err_per_pzt": per.tolist(),
            "drift_norm_rel_err": (float(np.linalg.norm((a - b)[used])
                                         / max(norm_b, DRIFT_FLOOR_PX)) if used.any() else 0.0),
            "spread_rel_err": float(np.nanmean(spread)) if np.isfinite(spread).any() else 0.0,
            "lag_profile_rel_err": float(np.linalg.norm(np.nan_to_num(prof_s - prof_r))
                                         / max(float(np.linalg.norm(np.nan_to_num(prof_r))),
                                               DRIFT_FLOOR_PX)),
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
    on a frame is capped at the clearance of the current simulated position. The push
    scales with that radius (``R / radius_ref``). ``follow_blob=False`` lets the
    simulator's radius evolve freely from ``cfg.radius_um``.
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
                   drives: np.ndarray | None = None, positions: tuple | None = None,
                   repeats: int = 1) -> dict:
    """:func:`motion_statistics` of :func:`replay` (positions rounded to integer px), with the
    open-channel drift (:func:`open_channel` of the simulated positions, logged blob radius,
    exactly as for the real log). ``positions`` reuses an existing replay; ``repeats`` > 1
    pools that many replays with seeds ``seed, seed + 1000, ...`` (less simulation noise on
    a short log)."""
    if positions is not None:
        reps = [positions]
    else:
        drives = drives_of(log, cfg.n_pzt) if drives is None else drives
        reps = [replay(log, layout, cfg, seed + 1000 * k, drives) for k in range(repeats)]
    r = blob_radius_px(log, cfg, layout.um_per_px)
    xs = np.concatenate([p[0] for p in reps])
    ys = np.concatenate([p[1] for p in reps])
    n = len(reps)
    return motion_statistics(xs, ys, np.tile(log.piezo, n), np.tile(log.start, n),
                             n_pzt=cfg.n_pzt, freq=np.tile(log.freq, n),
                             open_frames=open_channel(layout, xs, ys, np.tile(r, n)),
                             vpp=np.tile(log.vpp, n), radius_px=np.tile(r, n))


def _repeats_for(log: BenchLog, frames: int = 8000) -> int:
    """Replays to pool so that a fit sees about ``frames`` simulated frames (at most 4)."""
    return int(min(4, max(1, math.ceil(frames / max(len(log), 1)))))


# ----------------------------------------------------------------------------- factors
@dataclass
class SessionFactors:
    """What changes between bench sessions, on top of the shared physics.

    * ``drive``: overall drive efficiency, scales every PZT's push and the bias (the
      acoustic coupling of the day: gel, chip seating, transducer temperature);
    * ``resonance``: scale of the bubbles' median radius ``bubble_radius_um`` (below 1:
      smaller bubbles, resonance at a higher frequency); the response stays 1 at
      ``freq_ref_hz``, so it moves how the push depends on the frequency, not its level;
    * ``pzt``: per-PZT efficiencies around the shared gains (geometric mean 1), scale each
      PZT's open-channel velocity ``g_i + b``;
    * ``noise``: scale of the random per-frame displacement (``noise_um``);
    * ``burst``: scale of the burst shape ``burst_shape`` (a smaller shape makes the push
      burstier, so more frames carry no motion: it sets the share of frames without motion
      at a given drift).

    :meth:`apply` delegates to :meth:`Randomization.apply_factors`, the one definition of
    how the factors act, shared with domain randomisation.
    """

    drive: float = 1.0
    pzt: tuple = (1.0,) * N_PZT
    noise: float = 1.0
    burst: float = 1.0
    resonance: float = 1.0

    def apply(self, cfg: PhysicsConfig) -> PhysicsConfig:
        """``cfg`` with these factors applied."""
        return Randomization.apply_factors(cfg, drive=self.drive, pzt=self.pzt,
                                           noise=self.noise, burst=self.burst,
                                           resonance=self.resonance)

    def as_dict(self) -> dict:
        """Plain numbers, rounded (for JSON and the physics file's header)."""
        return {"drive": round(float(self.drive), 4),
                "resonance": round(float(self.resonance), 4),
                "noise": round(float(self.noise), 4), "burst": round(float(self.burst), 4),
                "pzt": [round(float(v), 4) for v in self.pzt]}


def _gmean(v: np.ndarray) -> float:
    v = np.asarray(v, dtype=np.float64)
    return float(np.exp(np.log(v).mean()))


def _noise_loss(sim: dict, real: dict) -> float:
    """Distance of the displacement distributions: the CDF at 0 ... 20 px (weighted where
    the median lies), a penalty when the plain median differs (integer-pixel steps), the
    p90 (interpolated), mean and p99 (relative, floored at a pixel)."""
    s, r = sim["displacement"], real["displacement"]
    cdf = sum(w * (s["cdf"][k] - r["cdf"][k]) ** 2 for k, w in
              (("0", 1), ("1", 2), ("1.414", 2), ("2", 1), ("3", 1), ("5", 1), ("10", 1),
               ("20", 1)))
    f = DISPLACEMENT_FLOOR_PX
    return (20 * cdf + 0.05 * (s["median"] != r["median"])
            + _rel(s["p90_interp"], r["p90_interp"], f) ** 2
            + 0.25 * _rel(s["mean"], r["mean"], f) ** 2
            + 0.1 * _rel(s["p99"], r["p99"], f) ** 2)


def _drift_ratio(sim: np.ndarray, real: np.ndarray, count: np.ndarray | None = None
                 ) -> tuple[float, np.ndarray]:
    """(overall, per PZT) least-squares scale of the simulated drift onto the real one."""
    s, r = np.nan_to_num(sim), np.nan_to_num(real)
    w = np.ones(len(s)) if count is None else np.asarray(count, dtype=np.float64)
    per = (s * r).sum(1) / np.maximum((s * s).sum(1), 1e-9)
    per = np.where((s * s).sum(1) > 1e-9, per, 1.0)
    overall = float((w * (s * r).sum(1)).sum() / max(float((w * (s * s).sum(1)).sum()), 1e-9))
    return overall, per


def fit_session(log: BenchLog, layout: Layout, shared: PhysicsConfig,
                factors: Sequence[str] = DEFAULT_FACTORS, seed: int = 0,
                real: dict | None = None, repeats: int | None = None,
                start: SessionFactors | None = None, record: list | None = None,
                quick: bool = False, on_step: Callable[[dict], None] | None = None
                ) -> SessionFactors:
    """Fit the per-session factors named in ``factors`` on top of ``shared`` to one log.

    1. ``drive`` (and ``pzt``): secant steps on the drift at ``DRIFT_LAG`` (all frames):
       each multiplies the drive by the least-squares ratio of real to simulated drift,
       raised to one over the measured elasticity of the simulated drift (per PZT: its
       efficiency by its own ratio, shrunk where it has few frames), clipped to
       ``FACTOR_BOUNDS``.
    2. ``resonance``: a grid (``RESONANCE_GRID``) scored on the along-drift by frequency
       band (:func:`_band_loss`, the drive rescaled to the best level for each point), then
       one more drive step. A log with a single frequency band cannot tell, and keeps 1.
    3. ``noise`` and ``burst`` on a joint grid (they trade off): 0.5-2x of the current
       values, then 0.84-1.19x, scored on the displacement distribution
       (:func:`_noise_loss`); then one more drive step. Per-PZT steps are shrunk where a
       PZT has few frames (``PZT_PRIOR_FRAMES``).

    A short log is replayed ``repeats`` times (default :func:`_repeats_for`) and pooled.
    ``record`` (a list) receives the searched points, and ``on_step`` is called with each
    (a progress bar: :func:`fit_steps` says how many there will be); ``quick`` searches a
    coarser grid.
    """
    unknown = set(factors) - set(FACTOR_NAMES)
    if unknown:
        raise CalibrationError(f"unknown session factor(s) {sorted(unknown)}; known: "
                               f"{list(FACTOR_NAMES)}")
    real = log_statistics(log, layout) if real is None else real
    if not real["displacement"].get("n"):
        raise CalibrationError(f"bench log {log.name}: no within-episode moves to fit")
    repeats = _repeats_for(log) if repeats is None else repeats
    drives = drives_of(log, shared.n_pzt)
    f = replace(start) if start is not None else SessionFactors(pzt=(1.0,) * shared.n_pzt)
    record = [] if record is None else record

    def note(entry: dict) -> None:
        record.append(entry)
        if on_step is not None:
            on_step(entry)

    def stats(fac: SessionFactors) -> dict:
        return sim_statistics(log, layout, fac.apply(shared), seed, drives, repeats=repeats)

    def clip(name: str, v: np.ndarray | float) -> np.ndarray | float:
        lo, hi = FACTOR_BOUNDS[name]
        return np.clip(v, lo, hi)

    last: list = []  # (log drive, log ratio) of the previous step, for the secant

    def drive_steps(fac: SessionFactors, n: int) -> SessionFactors:
        # The simulated drift grows more slowly than the drive (walls block, latency and
        # command switching cut pushes short), so the step divides the log ratio by the
        # elasticity d ln(drift) / d ln(drive) measured between successive steps.
        for _ in range(n):
            sim = stats(fac)
            overall, per = _drift_ratio(sim["drift"], real["drift"], real["count"])
            overall = max(overall, 0.02)
            note({"step": "drive", **fac.as_dict(),
                           "drift_rel_err": relative_errors(sim, real)["drift_rel_err"]})
            elastic = 1.0
            here = (math.log(fac.drive), math.log(overall))
            if last and abs(here[0] - last[0][0]) > 0.02:
                elastic = float(np.clip(-(here[1] - last[0][1]) / (here[0] - last[0][0]),
                                        0.25, 1.5))
            last[:] = [here]
            drive = float(clip("drive", fac.drive * overall ** (1 / elastic)))
            pzt = np.asarray(fac.pzt, dtype=np.float64)
            if "pzt" in factors:
                # Each PZT's deviation from the overall ratio, shrunk by its data: about
                # PZT_PRIOR_FRAMES frames give half a step (a PZT's mean drift over 300
                # frames is uncertain by ~15%).
                w = real["count"] / (real["count"] + PZT_PRIOR_FRAMES)
                # Not divided by the elasticity: a PZT whose push walls block would
                # otherwise have its efficiency pumped up for little drift.
                pzt = clip("pzt", pzt * (clip("pzt", per) / overall) ** w)
                pzt = pzt / _gmean(pzt)
            if "drive" not in factors:
                drive = fac.drive
            fac = replace(fac, drive=drive, pzt=tuple(float(v) for v in pzt))
        return fac

    if "resonance" in factors:
        # First, from the prior's centre: the resonance and the drive level together.
        f = _fit_resonance(f, stats, real, note, quick)
    if "drive" in factors or "pzt" in factors:
        f = drive_steps(f, 2 if "resonance" in factors else 3)
    noise_fit = [n for n in ("noise", "burst") if n in factors]
    cache: dict = {}
    grids = NOISE_GRIDS_QUICK if quick else NOISE_GRIDS
    for rnd, mults in enumerate(grids if noise_fit else ()):
        # A joint grid: noise and burst trade off (both set the share of still frames).
        best = None
        for mn, mb in itertools.product(*((mults if n in noise_fit else (1.0,))
                                          for n in ("noise", "burst"))):
            fac = replace(f, noise=float(clip("noise", f.noise * mn)),
                          burst=float(clip("burst", f.burst * mb)))
            key = (round(fac.noise, 4), round(fac.burst, 4))
            if key not in cache:
                cache[key] = _noise_loss(stats(fac), real)
                note({"step": f"noise round {rnd}", **fac.as_dict(), "loss": cache[key]})
            if best is None or cache[key] < best[0]:
                best = (cache[key], fac)
        f = best[1]
    if noise_fit and ("drive" in factors or "pzt" in factors):
        f = drive_steps(f, 1)
    return f


def fit_steps(factors: Sequence[str] = DEFAULT_FACTORS, quick: bool = False) -> int:
    """How many simulations :func:`fit_session` runs for ``factors`` (its ``on_step``
    calls; the resonance search stops early on a log without a usable frequency band)."""
    n = len(RESONANCE_GRID[::2] if quick else RESONANCE_GRID) if "resonance" in factors else 0
    drive = "drive" in factors or "pzt" in factors
    if drive:
        n += 2 if "resonance" in factors else 3
    noise_fit = [k for k in ("noise", "burst") if k in factors]
    if noise_fit:
        points = [len(g) ** len(noise_fit) for g in (NOISE_GRIDS_QUICK if quick else NOISE_GRIDS)]
        # Every round after the first holds the previous best at its centre (cached).
        n += points[0] + sum(p - 1 for p in points[1:]) + (1 if drive else 0)
    return n


def _band_loss(sim: dict, real: dict, drive: float = 1.0,
               elasticity: float = DRIFT_ELASTICITY, cells: str = "band"
               ) -> tuple[float, float, int]:
    """(score, drive multiplier, bands used) of the along-drift by frequency band (or by
    the cells ``along_by_{cells}`` of :func:`motion_statistics`, e.g. ``"drive"``).

    Each band with ``BAND_MIN_FRAMES`` frames gives the log ratio real / simulated of its
    mean drift along the commanded PZT, weighted by the inverse variance of that ratio
    (``std^2 / (n mean^2)`` of the real and the simulated mean). The drive multiplier
    ``k`` is the MAP level: the simulated drift moves as ``k^elasticity``, and the session's
    drive ``drive * k`` has the log-normal prior ``DRIVE_PRIOR``. ``score`` is the weighted
    squared residual plus that prior term. One band is enough: the prior then decides how
    much of a mismatch is a drive and how much a resonance (see :func:`_fit_resonance`).
    """
    if f"along_by_{cells}" not in real or f"along_by_{cells}" not in sim:
        return 0.0, 1.0, 0
    n = np.asarray(real[f"count_by_{cells}"], dtype=np.float64)
    r, s = real[f"along_by_{cells}"], sim[f"along_by_{cells}"]
    ok = (n >= BAND_MIN_FRAMES) & np.isfinite(r) & np.isfinite(s) & (r > 0.05) & (s > 0.05)
    if not ok.any():
        return 0.0, 1.0, 0
    ns = np.asarray(sim[f"count_by_{cells}"], dtype=np.float64)[ok]
    var = (real[f"along_std_by_{cells}"][ok] ** 2 / (n[ok] * r[ok] ** 2)
           + sim[f"along_std_by_{cells}"][ok] ** 2 / (np.maximum(ns, 1) * s[ok] ** 2))
    # Frames hold one command for several frames: ~BAND_FRAMES_PER_SAMPLE per independent one.
    w = 1.0 / np.maximum(var * BAND_FRAMES_PER_SAMPLE, 1e-6)
    lr = np.log(r[ok] / s[ok])
    e, prior = elasticity, 1.0 / DRIVE_PRIOR ** 2
    log_k = float(((w * lr).sum() * e - prior * math.log(drive)) / ((w * e * e).sum() + prior))
    score = float((w * (lr - e * log_k) ** 2).sum() + prior * (math.log(drive) + log_k) ** 2)
    return score, math.exp(log_k), int(ok.sum())


def _fit_resonance(f: SessionFactors, stats: Callable[[SessionFactors], dict], real: dict,
                   note: Callable[[dict], None], quick: bool) -> SessionFactors:
    """The resonance factor and the drive level, jointly: a MAP search over
    :data:`RESONANCE_GRID` (absolute values) scored by :func:`_band_loss` plus the prior
    ``(ln r / RESONANCE_PRIOR)^2``.

    Why both: on the lab's runs the sessions' drift near resonance (2.5-2.9 MHz) differs
    by about 20%, but at 2 MHz, in the tail of the bubbles' resonance, by a factor of three
    (``benchmarks/calibration.py`` prints the drift by band). A bubble size that moves
    explains that pattern, a drive efficiency does not. So a log that covers only 2 MHz
    (the first minutes of the lab's sweeps) sets mainly the resonance, and the drive only
    as far as its prior lets it. The search is skipped when no band has enough frames."""
    grid = RESONANCE_GRID[::2] if quick else RESONANCE_GRID
    best = None
    for value in grid:
        fac = replace(f, resonance=float(np.clip(value, *FACTOR_BOUNDS["resonance"])))
        loss, k, used = _band_loss(stats(fac), real, fac.drive)
        if not used:
            return f
        score = loss + (math.log(fac.resonance) / RESONANCE_PRIOR) ** 2
        note({"step": "resonance", **fac.as_dict(), "loss": loss, "score": score})
        if best is None or score < best[0]:
            best = (score, replace(fac, drive=float(np.clip(fac.drive * k,
                                                            *FACTOR_BOUNDS["drive"]))))
    return best[1]


# ----------------------------------------------------------------------------- shared fit
def command_factor(log: BenchLog, cfg: PhysicsConfig, lag: int = DRIFT_LAG) -> np.ndarray:
    """Mean open-space drive factor ``vpp_factor(Vpp) S(f)`` per PZT over the frames that
    :func:`motion_statistics` attributes to it at ``lag`` (the factor the gain is scaled by)."""
    resp = {f: float(resonance_response(f, cfg)) for f in np.unique(np.round(log.freq, -3))}
    k = np.array([resp[f] for f in np.round(log.freq, -3)]) * vpp_factor(log.vpp, cfg)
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


def pooled_statistics(logs: Sequence[BenchLog], layout: Layout,
                      cfgs: Sequence[PhysicsConfig], seed: int = 0,
                      drives: Sequence[np.ndarray] | None = None) -> dict:
    """:func:`motion_statistics` of the replays of several sessions, each with its own
    config (its session factors applied), pooled as one record."""
    xs, ys = [], []
    for i, (log, cfg) in enumerate(zip(logs, cfgs, strict=True)):
        x, y = replay(log, layout, cfg, seed, None if drives is None else drives[i])
        xs.append(x)
        ys.append(y)
    cat = concat(logs)
    x, y = np.concatenate(xs), np.concatenate(ys)
    return motion_statistics(x, y, cat.piezo, cat.start, n_pzt=cfgs[0].n_pzt, freq=cat.freq,
                             open_frames=open_channel(layout, x, y, blob_radius_px(
                                 cat, cfgs[0], layout.um_per_px)))


def fit_gains(logs: Sequence[BenchLog], layout: Layout, shared: PhysicsConfig,
              factors: Sequence[SessionFactors], real: dict, iterations: int = 3,
              seed: int = 0, key: str = "drift_open", verbose: bool = False
              ) -> tuple[PhysicsConfig, dict, list]:
    """Fixed-point fit of the shared per-PZT gains and bias to the pooled real drift ``key``.

    ``key`` is ``"drift_open"`` (default: the drift at ``DRIFT_LAG`` over frames in open
    channel, :func:`open_channel`, where walls neither block nor slow the swarm) or
    ``"drift"``. Each session is replayed with its factors. The simulated drift of PZT *i*
    is about ``a V_i / (fps um_per_px)`` with ``V_i = k_i g_i + b`` (um/s; ``k_i`` the mean
    command factor ``(Vpp/vpp_ref)^2 S(f)``, ``a`` the attenuation by latency, command
    switching, the swarm size and the session factors, measured on each iteration). Each
    iteration moves ``V_i`` by the drift error, ``V_i += fps um_per_px e_i / a``, then
    splits it: ``b = mean_i V_i`` and ``g_i = (V_i - b) / k_i``. A PZT is on in every logged
    frame, so only this split is identifiable: the drive-weighted gains sum to zero and the
    bias takes the common part. Each ``|V_i|`` is capped at ``SPEED_CAP`` times the fastest
    real drift of ``key``: on the chip some pushes (down, up-left) are mostly blocked by
    walls in the replay, and without the cap the fit would pump their gains to thousands
    of um/s to win back a little drift.
    """
    k = command_factor(concat(logs), shared)
    scale = shared.fps * layout.um_per_px
    gain = np.asarray(shared.gain_um_s, dtype=np.float64).copy()
    bias = np.asarray(shared.bias_um_s, dtype=np.float64).copy()
    drives = [drives_of(log, shared.n_pzt) for log in logs]
    history = []
    sim = None
    cfg = shared
    for it in range(iterations + 1):
        cfg = cfg.with_updates(gain_um_s=tuple(map(tuple, np.round(gain, 1))),
                               bias_um_s=tuple(np.round(bias, 1)))
        sim = pooled_statistics(logs, layout, [f.apply(cfg) for f in factors], seed, drives)
        err = np.nan_to_num(real[key] - sim[key])
        rel = relative_errors(sim, real)
        history.append({"iteration": it, "drift_rel_err": rel["drift_rel_err"],
                        "drift_open_rel_err": rel.get("drift_open_rel_err")})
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
        cap = SPEED_CAP * scale * float(np.nanmax(np.linalg.norm(real[key], axis=1)))
        norm = np.linalg.norm(v, axis=1, keepdims=True)
        v = v * np.minimum(1.0, cap / np.maximum(norm, 1e-9))
        bias = v.mean(0)
        gain = (v - bias) / k[:, None]
    return cfg, sim, history


def normalize_factors(shared: PhysicsConfig, factors: Sequence[SessionFactors]
                      ) -> tuple[PhysicsConfig, list[SessionFactors]]:
    """Move the common part of the sessions' factors into the shared physics.

    Afterwards the factors of the sessions fitted together have geometric mean 1 (drive,
    noise, burst, and each PZT's efficiency across the sessions); every session's physics
    is unchanged (the factors compose multiplicatively, see
    :meth:`Randomization.apply_factors`).
    """
    if not factors:
        return shared, []
    drive = _gmean([f.drive for f in factors])
    noise = _gmean([f.noise for f in factors])
    burst = _gmean([f.burst for f in factors])
    res = _gmean([f.resonance for f in factors])
    pzt = np.array([np.asarray(f.pzt, dtype=np.float64) for f in factors])
    common_pzt = np.exp(np.log(pzt).mean(0))  # per PZT across the sessions
    common = SessionFactors(drive=drive, pzt=tuple(common_pzt), noise=noise, burst=burst,
                            resonance=res)
    out = [SessionFactors(drive=f.drive / drive, pzt=tuple(float(v) for v in p / common_pzt),
                          noise=f.noise / noise, burst=f.burst / burst,
                          resonance=f.resonance / res)
           for f, p in zip(factors, pzt, strict=True)]
    return _round_cfg(common.apply(shared)), out


def _round_cfg(cfg: PhysicsConfig) -> PhysicsConfig:
    """Round the fitted numbers to a readable precision (0.1 um/s, 3 decimals)."""
    return cfg.with_updates(gain_um_s=tuple(tuple(round(float(v), 1) for v in g)
                                            for g in cfg.gain_um_s),
                            bias_um_s=tuple(round(float(v), 1) for v in cfg.bias_um_s),
                            noise_um=round(float(cfg.noise_um), 4),
                            burst_shape=round(float(cfg.burst_shape), 4),
                            bubble_radius_um=round(float(cfg.bubble_radius_um), 4))


def fit_drive_law(logs: Sequence[BenchLog], layout: Layout, base: PhysicsConfig,
                  laws: Sequence[tuple[float, float]] = DRIVE_LAW_GRID, seed: int = 0,
                  fraction: float = 0.2, record: list | None = None,
                  log: Callable[[str], None] | None = None) -> PhysicsConfig:
    """The drive law ``push ~ (Vpp / vpp_ref)^p (R / radius_ref)^q`` (``p`` above
    ``vpp_ref``, see :func:`~microdreamer.physics.vpp_factor`) under which a session's
    factors stay the same along the run: ``base`` with the ``(vpp_exponent,
    size_exponent)`` of ``laws`` that scores best.

    Each law is scored on every log by the check a lab relies on: ``SHORT_LOG_FACTORS``
    fitted on the log's first ``fraction`` of rows predict its remaining rows; the score
    is the sum of the displacement median, p90 and drift errors there, over the logs (a
    cross-validation inside the logs given, so a held-out session stays unseen). The
    shared gains are refitted under each law first (:func:`fit_gains`, every log with unit
    factors): a law changes how much each PZT's frames are pushed.

    Why it is needed: on the lab's bench the push does not grow as ``Vpp^2`` with a drift
    linear in the swarm's size. The lab raised Vpp from 10 to 14 V as the swarm grew (Vpp
    and blob radius correlate at 0.8-0.9 in two of its runs), and at 14 V the big swarm
    moved no faster than the small one at 10 V. Under ``Vpp^2 R`` a session's drive fitted
    on the first 20% of a run was half the one fitted on the rest (0.58 against 1.12), so
    a short head could not predict the rest. The fit of the along-drift per Vpp x radius
    cell picks the opposite law: the logged blob looks larger in open channel and smaller
    against a wall, and a size law stands in for the walls there; it does not transfer
    along a run. ``record`` (a list) receives each law's score."""
    say = log or (lambda s: None)
    best = None
    real = log_statistics(concat(logs), layout)
    unit = [SessionFactors(pzt=(1.0,) * base.n_pzt) for _ in logs]
    for p, q in laws:
        cfg = base.with_updates(vpp_exponent=float(p), size_exponent=float(q))
        cfg, _, _ = fit_gains(logs, layout, cfg, unit, real, iterations=2, seed=seed)
        score = 0.0
        for lg in logs:
            head, rest = lg.split(fraction=fraction)
            f = fit_session(head, layout, cfg, SHORT_LOG_FACTORS, seed, repeats=2, quick=True)
            _, _, err = evaluate(rest, layout, f.apply(cfg), seed + 1)
            score += (err["displacement_median_interp_rel_err"]
                      + err["displacement_p90_rel_err"] + err["drift_rel_err"])
        say(f"  drive law Vpp^{p:g} R^{q:g}: head-to-rest score {score:.3f}")
        if record is not None:
            record.append({"vpp_exponent": p, "size_exponent": q, "score": score})
        if best is None or score < best[0]:
            best = (score, cfg)
    return best[1]


@dataclass
class SharedFit:
    """The result of :func:`fit_shared`: the shared physics, the factors of each fitted
    session (normalised: geometric mean 1) and a record of the searches."""

    physics: PhysicsConfig
    factors: list[SessionFactors]
    record: dict = field(default_factory=dict)


def fit_shared(logs: Sequence[BenchLog], layout: Layout, base: PhysicsConfig | None = None,
               factors: Sequence[str] = DEFAULT_FACTORS, rounds: int = 2,
               latencies: Sequence[int] | None = None, seed: int = 0, quick: bool = False,
               log: Callable[[str], None] | None = None,
               on_step: Callable[[dict], None] | None = None,
               drive_laws: Sequence[tuple[float, float]] | None = None) -> SharedFit:
    """Fit the shared physics on several sessions, each with its own factors.

    Alternates ``rounds`` times: the session factors of each log (:func:`fit_session`, on
    top of the current shared physics), their common part moved into the shared physics
    (:func:`normalize_factors`), then the shared gains and bias on the pooled open-channel
    drift with every session replayed with its factors (:func:`fit_gains`). The latency
    (``latencies``; default: keep ``base``'s) is chosen on the first round by the pooled
    drift lag profile, the drive law (``drive_laws``, :func:`fit_drive_law`; default: keep
    ``base``'s) before everything else. The shared noise tail (``noise_dof``) is searched
    on a small grid with the factors held. ``log`` receives progress lines and ``on_step``
    every session fit's searched points (:func:`shared_fit_steps` says about how many).
    """
    say = log or (lambda s: None)
    cfg = base or PhysicsConfig()
    it = 2 if quick else 3
    fac = [SessionFactors(pzt=(1.0,) * cfg.n_pzt) for _ in logs]
    real = log_statistics(concat(logs), layout)
    reals = [log_statistics(lg, layout) for lg in logs]
    record: dict = {"rounds": []}
    if drive_laws:
        cfg = fit_drive_law(logs, layout, cfg, drive_laws, seed,
                            record=record.setdefault("drive_law_search", []), log=say)
    for rnd in range(rounds):
        t0 = time.time()
        fac = [fit_session(lg, layout, cfg, factors, seed, real=r, start=f,
                           repeats=1 if quick or len(lg) > 4000 else None, quick=quick,
                           on_step=on_step)
               for lg, r, f in zip(logs, reals, fac, strict=True)]
        cfg, fac = normalize_factors(cfg, fac)
        if rnd == 0 and latencies:
            best = None
            for lat in latencies:
                c, sim, _ = fit_gains(logs, layout, cfg.with_updates(latency_frames=lat), fac,
                                      real, iterations=it, seed=seed)
                score = relative_errors(sim, real)["lag_profile_rel_err"]
                say(f"  latency {lat}: lag profile err {score:.3f}")
                record.setdefault("latency_search", []).append(
                    {"latency_frames": lat, "lag_profile_rel_err": score})
                if best is None or score < best[0]:
                    best = (score, c)
            cfg = best[1]
        else:
            cfg, sim, hist = fit_gains(logs, layout, cfg, fac, real, iterations=it, seed=seed)
        if not quick and rnd == rounds - 1:
            best = None
            for dof in (0.85, 1.0, 1.2):
                c = cfg.with_updates(noise_dof=round(cfg.noise_dof * dof, 3))
                sim = pooled_statistics(logs, layout, [f.apply(c) for f in fac], seed)
                loss = _noise_loss(sim, real)
                record.setdefault("dof_search", []).append({"noise_dof": c.noise_dof,
                                                            "loss": loss})
                if best is None or loss < best[0]:
                    best = (loss, c)
            cfg = best[1]
        sim = pooled_statistics(logs, layout, [f.apply(cfg) for f in fac], seed)
        rel = relative_errors(sim, real)
        record["rounds"].append({"round": rnd, "factors": [f.as_dict() for f in fac],
                                 "drift_rel_err": rel["drift_rel_err"],
                                 "p90_rel_err": rel["displacement_p90_rel_err"],
                                 "seconds": round(time.time() - t0, 1)})
        say(f"  round {rnd}: pooled drift err {rel['drift_rel_err']:.3f}, p90 err "
            f"{rel['displacement_p90_rel_err']:.3f}; drive "
            + ", ".join(f"{f.drive:.2f}" for f in fac) + f" ({time.time() - t0:.0f} s)")
    return SharedFit(_round_cfg(cfg), fac, record)


def shared_fit_steps(sessions: int, factors: Sequence[str] = DEFAULT_FACTORS,
                     rounds: int = 2, quick: bool = False) -> int:
    """About how many ``on_step`` calls :func:`fit_shared` makes (its session fits; the
    shared gains' own simulations are not counted)."""
    return rounds * sessions * fit_steps(factors, quick)


def heldout_steps(sessions: int, factors: Sequence[str] = DEFAULT_FACTORS,
                  head_factors: Sequence[str] = SHORT_LOG_FACTORS, quick: bool = False,
                  episodes_too: bool = False) -> int:
    """About how many ``on_step`` calls :func:`heldout_check` makes on ``sessions`` logs."""
    head = fit_steps(head_factors, quick) * (2 if episodes_too else 1)
    return shared_fit_steps(sessions - 1, factors, 1 if quick else 2, quick) + head


# ----------------------------------------------------------------------------- checks
def evaluate(log: BenchLog, layout: Layout, cfg: PhysicsConfig, seed: int = 1,
             real: dict | None = None) -> tuple[dict, dict, dict]:
    """(real statistics, simulated statistics, relative errors) of ``cfg`` on ``log``
    (``seed`` a fresh noise stream, not the one fitted on)."""
    real = log_statistics(log, layout) if real is None else real
    sim = sim_statistics(log, layout, cfg, seed)
    return real, sim, relative_errors(sim, real)


def heldout_check(logs: Sequence[BenchLog], layout: Layout, index: int,
                  base: PhysicsConfig | None = None,
                  factors: Sequence[str] = DEFAULT_FACTORS,
                  fraction: float = 0.2, seed: int = 0, quick: bool = False,
                  log: Callable[[str], None] | None = None, episodes_too: bool = False,
                  head_factors: Sequence[str] = SHORT_LOG_FACTORS,
                  on_step: Callable[[dict], None] | None = None,
                  drive_laws: Sequence[tuple[float, float]] | None = None) -> dict:
    """Leave-one-session-out: fit the shared physics (with ``factors`` per training session)
    on every log but ``logs[index]``, starting from ``base`` (default
    :func:`uninformed_physics`, which has seen no log), fit only that log's
    ``head_factors`` on its first ``fraction`` of rows, and predict the rest. Returns the
    errors on the rest, with the errors of the shared physics alone (no session factors)
    beside them. With ``episodes_too``, also the same with the
    factors fitted on every ``1/fraction``-th episode and checked on the others
    (``episodes_split``): it separates a session that changes along the run (the head
    does not represent the rest) from factors that do not transfer. ``on_step`` as in
    :func:`fit_shared`, over every fit here (:func:`heldout_steps`)."""
    train = [lg for i, lg in enumerate(logs) if i != index]
    held = logs[index]
    base = base or uninformed_physics(N_PZT)
    fit = fit_shared(train, layout, base, factors, rounds=1 if quick else 2, seed=seed,
                     quick=quick, log=log, on_step=on_step, drive_laws=drive_laws)
    head, rest = held.split(fraction=fraction)
    f = fit_session(head, layout, fit.physics, head_factors, seed, quick=quick,
                    repeats=2 if quick else None, on_step=on_step)
    real_rest = log_statistics(rest, layout)
    _, _, err = evaluate(rest, layout, f.apply(fit.physics), seed + 1, real_rest)
    _, _, err_shared = evaluate(rest, layout, fit.physics, seed + 1, real_rest)
    # How far the session's own head is from its rest: the bench changes along a run.
    err_head = relative_errors(log_statistics(head, layout), real_rest)
    out = {"heldout": held.name, "trained_on": [lg.name for lg in train],
           "head_rows": len(head), "rest_rows": len(rest), "factors": f.as_dict(),
           "head_factors": list(head_factors),
           "train_factors": [g.as_dict() for g in fit.factors],
           "shared_physics": physics_params(fit.physics),
           "drive_law": {"vpp_exponent": fit.physics.vpp_exponent,
                         "size_exponent": fit.physics.size_exponent},
           "errors": err, "errors_shared_only": err_shared,
           "errors_real_head_vs_rest": err_head,
           "sampling_floor": sampling_floor(rest, layout, seed=seed)}
    if episodes_too:
        every = max(2, int(round(1 / fraction)))
        part, others = held.episode_split(every)
        g = fit_session(part, layout, fit.physics, head_factors, seed, quick=quick,
                        repeats=2 if quick else None, on_step=on_step)
        _, _, err_ep = evaluate(others, layout, g.apply(fit.physics), seed + 1)
        out["episodes_split"] = {"every": every, "fit_rows": len(part),
                                 "check_rows": len(others), "factors": g.as_dict(),
                                 "errors": err_ep}
    return out


def sampling_floor(log: BenchLog, layout: Layout | None = None, resamples: int = 20,
                   seed: int = 0) -> dict:
    """How far a log's statistics move by chance: the mean relative errors (the headline
    definitions of :func:`relative_errors`) of episode-bootstrap resamples of ``log``
    against the log itself.

    A simulator that predicted the session's expected statistics exactly would still show
    about these errors against the one recorded sample, so they are the floor under any
    held-out check on ``log``: the frames of one command are correlated (a command is held
    ~8 frames, an episode stays in one part of the chip), and a PZT's mean drift over a few
    hundred frames is uncertain by tens of percent. Returns ``{key: mean}`` for the
    displacement median (interpolated), p90 and the drift, plus ``resamples``."""
    real = log_statistics(log, layout)
    episode = np.cumsum(log.start) - 1
    rows_of = np.split(np.arange(len(log)), np.flatnonzero(log.start)[1:])
    rng = np.random.default_rng(seed)
    keys = ("displacement_median_interp_rel_err", "displacement_p90_rel_err", "drift_rel_err")
    errs = {k: [] for k in keys}
    for _ in range(resamples):
        pick = rng.integers(0, episode[-1] + 1, size=episode[-1] + 1)
        rows = np.concatenate([rows_of[i] for i in pick])
        sub = log.subset(rows)
        sub.start = np.r_[True, np.diff(rows) != 1]  # every drawn episode starts anew
        err = relative_errors(log_statistics(sub, layout), real)
        for k in keys:
            errs[k].append(err[k])
    return {**{k: float(np.mean(v)) for k, v in errs.items()}, "resamples": resamples}


def explain_sessions(logs: Sequence[BenchLog], layout: Layout, shared: PhysicsConfig,
                     seed: int = 0, steps: Sequence[Sequence[str]] | None = None,
                     quick: bool = False) -> dict:
    """Which factors explain the differences between sessions: fit each log's factors on
    top of ``shared`` with a growing set (none, drive, + resonance, + noise, + pzt, + burst)
    and report
    each log's in-sample errors per set, and the factors' values. A factor earns its place
    when it lowers the errors of the logs that differ."""
    steps = steps or [(), ("drive",), ("drive", "resonance"), ("drive", "resonance", "noise"),
                      ("drive", "resonance", "noise", "pzt"),
                      ("drive", "resonance", "noise", "pzt", "burst")]
    out: dict = {"steps": [list(s) for s in steps], "sessions": {}}
    for lg in logs:
        real = log_statistics(lg, layout)
        rows = []
        for s in steps:
            f = SessionFactors(pzt=(1.0,) * shared.n_pzt)
            if s:
                f = fit_session(lg, layout, shared, s, seed, real=real, quick=quick)
            _, sim, err = evaluate(lg, layout, f.apply(shared), seed + 1, real)
            rows.append({"factors": list(s), "fitted": f.as_dict(),
                         "median_rel_err": err["displacement_median_interp_rel_err"],
                         "p90_rel_err": err["displacement_p90_rel_err"],
                         "drift_rel_err": err["drift_rel_err"],
                         "zero_frac_err": err["zero_frac_err"],
                         "spread_rel_err": err["spread_rel_err"]})
        out["sessions"][lg.name] = rows
    return out


def session_summary(log: BenchLog, layout: Layout | None = None) -> dict:
    """Each session's own statistics, for comparing sessions before any fit: displacement,
    share of frames without motion, drift along each PZT, the drive (Vpp, share of frames
    at a fixed frequency) and the swarm size."""
    st = log_statistics(log, layout)
    d = st["displacement"]
    along = st["along_by_lag"][DRIFT_LAG]
    return {"frames": len(log), "minutes": round(log.minutes, 2),
            "episodes": int(log.start.sum()),
            "median": d.get("median"), "median_interp": d.get("median_interp"),
            "p90": d.get("p90"), "mean": d.get("mean"), "zero_frac": d.get("zero_frac"),
            "along_drift": [None if not np.isfinite(v) else round(float(v), 3) for v in along],
            "mean_along_drift": float(np.nanmean(along)) if np.isfinite(along).any() else None,
            "along_by_band": [None if not np.isfinite(v) else round(float(v), 3)
                              for v in st["along_by_band"]],
            "count_by_band": [int(v) for v in st["count_by_band"]],
            "vpp_mean": float(log.vpp.mean()),
            "frac_2mhz": float((np.abs(log.freq - 2.0e6) < 5e4).mean()),
            "blob_radius_px_median": (None if log.radius_px is None
                                      else float(np.median(log.radius_px)))}


def usable_minutes(log: BenchLog, minutes: Sequence[float]) -> list[float]:
    """The head lengths of ``minutes`` that leave a rest to check on (200+ rows)."""
    return [m for m in minutes if m * 60 * log.fps < len(log) - 200]


def minutes_needed(log: BenchLog, layout: Layout, shared: PhysicsConfig,
                   minutes: Sequence[float] = (1, 2, 3, 5),
                   factors: Sequence[str] = SHORT_LOG_FACTORS, seed: int = 0,
                   rest_minutes: float | None = None, quick: bool = False,
                   on_step: Callable[[dict], None] | None = None) -> list[dict]:
    """How much data a session fit needs: for each N in ``minutes`` (shorter than the log),
    fit ``factors`` on the first N minutes and check on the rest (the same rest for every
    N: the rows after the longest head, or after ``rest_minutes``). ``on_step`` as in
    :func:`fit_session`, over all the fits."""
    usable = usable_minutes(log, minutes)
    if not usable:
        return []
    _, rest = log.split(minutes=rest_minutes if rest_minutes is not None else max(usable))
    real_rest = log_statistics(rest, layout)
    out = []
    for m in usable:
        head, _ = log.split(minutes=m)
        f = fit_session(head, layout, shared, factors, seed, quick=quick,
                        repeats=1 if quick else None, on_step=on_step)
        _, _, err = evaluate(rest, layout, f.apply(shared), seed + 1, real_rest)
        out.append({"minutes": m, "head_rows": len(head), "rest_rows": len(rest),
                    "factors": f.as_dict(),
                    "median_rel_err": err["displacement_median_interp_rel_err"],
                    "p90_rel_err": err["displacement_p90_rel_err"],
                    "drift_rel_err": err["drift_rel_err"]})
    return out


# ----------------------------------------------------------------------------- report
def open_channel_speed(cfg: PhysicsConfig) -> np.ndarray:
    """(n_pzt,) open-channel drift speed (um/s) of each PZT at the reference drive, bias
    included, for a swarm of ``radius_ref_um``: ``|g_i + b|``."""
    return np.linalg.norm(np.asarray(cfg.gain_um_s) + np.asarray(cfg.bias_um_s), axis=1)


def physics_params(cfg: PhysicsConfig) -> dict:
    """The fitted fields of ``cfg`` and its open-channel speeds (for reports)."""
    return {"gain_um_s": [list(g) for g in cfg.gain_um_s], "bias_um_s": list(cfg.bias_um_s),
            "noise_um": cfg.noise_um, "noise_dof": cfg.noise_dof,
            "noise_clip_um": cfg.noise_clip_um, "latency_frames": cfg.latency_frames,
            "burst_shape": cfg.burst_shape,
            "open_channel_speed_um_s": [round(float(v), 1) for v in open_channel_speed(cfg)]}


def _vec(v, spec: str) -> str:
    return f"({v[0]:{spec}},{v[1]:{spec}})"


def table(stats: dict[str, dict]) -> str:
    """Side-by-side text table of the statistics (columns: the keys of ``stats``)."""
    names = list(stats)
    lines = [f"{'statistic':<28}" + "".join(f"{n:>16}" for n in names)]
    for key in ("median", "p90", "mean", "p99", "zero_frac", "median_interp", "p90_interp"):
        lines.append(f"{'displacement ' + key:<28}" +
                     "".join(f"{stats[n]['displacement'].get(key, float('nan')):>16.3f}"
                             for n in names))
    for i, pzt in enumerate(PZT_NAMES[:len(stats[names[0]]["drift"])]):
        lines.append(f"{'drift ' + pzt:<28}" + "".join(
            f"{_vec(stats[n]['drift'][i], '+.2f'):>16}" for n in names))
    lines.append(f"{'mean motion':<28}" + "".join(
        f"{_vec(stats[n]['mean_motion'], '+.2f'):>16}" for n in names))
    return "\n".join(lines)


def jsonable(obj):
    """``obj`` with numpy values as plain Python (non-finite floats as None)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return jsonable(obj.item())
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


# ----------------------------------------------------------------------------- physics file
def write_physics_file(path: str | Path, cfg: PhysicsConfig, header: str = "") -> Path:
    """Write ``cfg`` as YAML with every :class:`PhysicsConfig` field at the top level (what
    ``MicroRobotEnv(physics=PATH)``, ``train ... env_kwargs.physics=PATH`` and the bench
    twin's ``twin.physics`` accept); ``header`` lines become ``#`` comments."""
    import yaml

    path = Path(path)
    data = jsonable(asdict(cfg))
    text = "".join(f"# {line}\n" if line else "#\n" for line in header.splitlines())
    text += yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=100)
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def read_physics_file(path: str | Path) -> dict:
    """The :class:`PhysicsConfig` fields in a physics YAML (top-level fields, or under a
    ``physics:`` mapping), lists as tuples. Raises ``FileNotFoundError`` for a missing file
    and ``ValueError`` naming unknown keys."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"physics file '{path}' does not exist (write one with "
                                "`microdreamer calibrate LOG.csv --chip MASK.png -o "
                                f"{path.name}`)")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as err:
        raise ValueError(f"physics file '{path}' is not valid YAML: {err}") from None
    if isinstance(data, dict) and isinstance(data.get("physics"), dict):
        data = data["physics"]
    if not isinstance(data, dict):
        raise ValueError(f"physics file '{path}' must hold a mapping of PhysicsConfig fields")
    known = {f.name for f in fields(PhysicsConfig)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"physics file '{path}': unknown physics parameter(s) {unknown}; "
                         f"known: {sorted(known)}")

    def tup(v):
        return tuple(tup(x) for x in v) if isinstance(v, list | tuple) else v

    return {k: tup(v) for k, v in data.items()}


# ----------------------------------------------------------------------------- CLI
CALIBRATE_HELP = """\
Fit a bench session from sweep logs: per-session factors (drive efficiency, noise
scale, per-PZT efficiencies; optionally bubble resonance and burst shape) on top of the
shared physics, print real vs
simulated statistics, report how many minutes of log the fit needs (fit on the first
N minutes, check on the rest) and write a physics YAML for
`microdreamer train ... env_kwargs.physics=physics.yaml` and the bench twin.

All LOGs are one session (pooled). The chip mask must have the pixels of the camera's
region of interest the logs were tracked in (white = free channel).

example:
  microdreamer calibrate sweeping_20240424-201505.csv \\
      --chip default_segmentation_vascular_large.png -o physics.yaml
"""


def calibrate_parser() -> argparse.ArgumentParser:
    """The ``microdreamer calibrate`` argument parser."""
    p = argparse.ArgumentParser(prog="microdreamer calibrate", description=CALIBRATE_HELP,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("logs", nargs="+", metavar="LOG.csv", help="bench sweep log(s) of one session")
    p.add_argument("--chip", required=True, metavar="MASK.png",
                   help="chip mask in the logs' pixels (PNG/NPY/NPZ, free space white)")
    p.add_argument("-o", "--out", default="physics.yaml", help="physics YAML to write")
    p.add_argument("--base", default=None, metavar="PHYSICS.yaml",
                   help="shared physics to fit on top of (default: the calibrated defaults)")
    p.add_argument("--factors", default=",".join(DEFAULT_FACTORS),
                   help=f"session factors to fit, comma-separated ({', '.join(FACTOR_NAMES)})")
    p.add_argument("--um-per-px", type=float, default=BENCH_UM_PER_PX,
                   help=f"chip scale (default {BENCH_UM_PER_PX}, the lab's bench camera)")
    p.add_argument("--fps", type=float, default=BENCH_FPS,
                   help=f"camera frames per second (one log row a frame; default {BENCH_FPS})")
    p.add_argument("--minutes", default="1,2,3",
                   help="heads (minutes) for the how-much-data check; '' skips it")
    p.add_argument("--max-rows", type=int, default=None, help="read only the first rows of "
                   "each log (a quick try)")
    p.add_argument("--quick", action="store_true",
                   help="coarser search, one replay per point (a first look in seconds)")
    p.add_argument("--seed", type=int, default=0)
    return p


def _step_text(entry: dict) -> str:
    """A fit step for the progress bar: what was searched and where."""
    return (f"{entry['step']}: drive {entry['drive']:.2f}, resonance {entry['resonance']:.2f}, "
            f"noise {entry['noise']:.2f}")


def calibrate_main(argv: list[str] | None = None) -> int:
    """Run ``microdreamer calibrate``; returns the exit status (0 ok, 2 bad input)."""
    from .progress import StepProgress

    args = calibrate_parser().parse_args(argv)

    def fail(msg: str) -> int:
        print(f"error: {msg}", file=sys.stderr)
        return 2

    t0 = time.time()
    try:
        factors = tuple(s.strip() for s in args.factors.split(",") if s.strip())
        bad = sorted(set(factors) - set(FACTOR_NAMES))
        if bad or not factors:
            return fail(f"--factors {args.factors!r}: choose from {', '.join(FACTOR_NAMES)}")
        if not (args.um_per_px > 0 and args.fps > 0):
            return fail("--um-per-px and --fps must be > 0")
        minutes = [float(m) for m in args.minutes.split(",") if m.strip()]
        base = PhysicsConfig()
        if args.base:
            base = PhysicsConfig().with_updates(**read_physics_file(args.base))
        if args.fps != base.fps:
            base = base.with_updates(fps=args.fps)
        logs = [read_log(f, args.max_rows, args.fps, base.n_pzt) for f in args.logs]
        layout = load_chip(args.chip, args.um_per_px)
        for lg in logs:
            check_log_on_chip(lg, layout)
        log = concat(logs)
        real = log_statistics(log, layout)
        if not real["displacement"].get("n"):
            return fail("the logs hold no within-episode moves (single-frame episodes?)")
    except (CalibrationError, FileNotFoundError, ValueError) as err:
        return fail(str(err))
    print(f"{len(log)} frames ({log.minutes:.1f} min at {args.fps:g} fps), "
          f"{int(log.start.sum())} episodes from {', '.join(log.files)}; chip "
          f"{layout.name} {layout.mask.shape[1]}x{layout.mask.shape[0]} px at "
          f"{layout.um_per_px} um/px")
    print(f"fitting session factors {', '.join(factors)} ...", flush=True)
    reps = 1 if args.quick else None
    with StepProgress(fit_steps(factors, args.quick), "fit") as bar:
        f = fit_session(log, layout, base, factors, args.seed, real=real, quick=args.quick,
                        repeats=reps, on_step=lambda e: bar.advance(_step_text(e)))
    fitted = _round_cfg(f.apply(base))
    _, sim, err = evaluate(log, layout, fitted, args.seed + 1, real)
    _, sim0, err0 = evaluate(log, layout, base, args.seed + 1, real)
    print(table({"real": real, "calibrated": sim, "base physics": sim0}))
    keys = (("displacement_median_interp_rel_err", "median (smoothed)"),
            ("displacement_p90_rel_err", "p90"), ("drift_rel_err", "drift per PZT"),
            ("zero_frac_err", "zero-motion share (abs)"))
    print(f"\n{'relative error':<28}{'calibrated':>14}{'base physics':>14}")
    for k, label in keys:
        print(f"{label:<28}{err[k]:>14.3f}{err0[k]:>14.3f}")
    print("session factors: " + ", ".join(f"{k} {v}" for k, v in f.as_dict().items()))
    needed = []
    # A few minutes of log set only the short-log factors (see SHORT_LOG_FACTORS).
    head_factors = tuple(x for x in factors if x in SHORT_LOG_FACTORS) or factors
    if minutes and len(logs) == 1:
        fits = len(usable_minutes(log, minutes))
        with StepProgress(fits * fit_steps(head_factors, args.quick), "how much data") as bar:
            needed = minutes_needed(log, layout, base, minutes, head_factors, args.seed,
                                    quick=args.quick,
                                    on_step=lambda e: bar.advance(_step_text(e)))
    elif minutes:
        print("(how-much-data check skipped: it needs a single log)")
    if needed:
        print(f"\nhow much data the fit needs ({', '.join(head_factors)} fitted on the first "
              f"minutes, checked on the last {needed[0]['rest_rows']} rows):")
        print(f"{'fit on first':<16}{'median err':>12}{'p90 err':>10}{'drift err':>11}"
              f"{'drive':>8}")
        for row in needed:
            print(f"{row['minutes']:>6g} min      {row['median_rel_err']:>12.3f}"
                  f"{row['p90_rel_err']:>10.3f}{row['drift_rel_err']:>11.3f}"
                  f"{row['factors']['drive']:>8.3f}")
    elif minutes and len(logs) == 1:
        print(f"(how-much-data check skipped: the log is only {log.minutes:.1f} min)")
    header = (f"microdreamer calibrate: {', '.join(log.files)} ({len(log)} frames), chip "
              f"{layout.name} at {layout.um_per_px} um/px\n"
              f"session factors on top of {'the defaults' if not args.base else args.base}: "
              f"{f.as_dict()}\n"
              f"in-sample errors: median {err['displacement_median_interp_rel_err']:.3f}, "
              f"p90 {err['displacement_p90_rel_err']:.3f}, drift {err['drift_rel_err']:.3f}\n"
              "use: microdreamer train ... env_kwargs.physics=THIS_FILE; bench twin: "
              "twin.physics: THIS_FILE")
    try:
        out = write_physics_file(args.out, fitted, header)
    except OSError as err_w:
        return fail(f"cannot write '{args.out}': {err_w}")
    print(f"\nwrote {out} ({time.time() - t0:.0f} s)")
    return 0
