"""Agent actions -> PZT drives, shared by the simulated envs and the bench env.

A drive is an array (n_pzt, 2) of (frequency Hz, Vpp) per PZT; Vpp 0 is off. The same
action means the same drive in simulation and on the bench, so a policy trained in one
runs unchanged in the other.

Action types: ``discrete`` (0 off, i = PZT i at ``drive_vpp`` / ``drive_freq_hz``, as on
the paper's bench), ``levels`` (off, then PZT x amplitude level x frequency level) and
``continuous`` (Box [-1, 1]^(2 n_pzt): frequency and amplitude per PZT; with
``exclusive`` only the PZT with the largest amplitude is driven, as the relay switch does).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

ACTION_TYPES = ("discrete", "levels", "continuous")


class ActionMap:
    """Maps actions of one action type to drives.

    Args:
        action_type: ``discrete`` | ``levels`` | ``continuous``.
        n_pzt: transducers.
        drive_vpp, drive_freq_hz: the drive of a discrete action.
        vpp_range, freq_range_hz: the ranges ``levels`` and ``continuous`` span.
        amplitude_levels, frequency_levels: grid of ``levels``.
        exclusive: one PZT at a time (``continuous`` keeps the strongest).
    """

    def __init__(self, action_type: str = "discrete", n_pzt: int = 8, drive_vpp: float = 6.0,
                 drive_freq_hz: float = 2.5e6, vpp_range: tuple = (6.0, 14.0),
                 freq_range_hz: tuple = (2.1e6, 2.9e6), amplitude_levels: int = 3,
                 frequency_levels: int = 3, exclusive: bool = True) -> None:
        if action_type not in ACTION_TYPES:
            raise ValueError(f"action_type '{action_type}' unknown; choose one of {ACTION_TYPES}")
        if not 0 < drive_vpp <= vpp_range[1]:
            raise ValueError(f"drive_vpp={drive_vpp} outside (0, {vpp_range[1]}] Vpp "
                             "(physics.vpp_range)")
        self.action_type, self.n_pzt = action_type, int(n_pzt)
        self.drive_vpp, self.drive_freq_hz = float(drive_vpp), float(drive_freq_hz)
        self.vpp_range = tuple(float(v) for v in vpp_range)
        self.freq_range_hz = tuple(float(v) for v in freq_range_hz)
        self.exclusive = bool(exclusive)
        self.table = self._table(int(amplitude_levels), int(frequency_levels))
        if action_type == "continuous":
            self.space: spaces.Space = spaces.Box(-1.0, 1.0, (2 * self.n_pzt,), np.float32)
        else:
            self.space = spaces.Discrete(len(self.table))

    def _table(self, amplitude_levels: int, frequency_levels: int) -> np.ndarray:
        """Discrete actions as (n_actions, n_pzt, 2) drives of (frequency, Vpp)."""
        n = self.n_pzt
        off = np.zeros((1, n, 2))
        off[..., 0] = self.drive_freq_hz
        if self.action_type == "levels":
            amps = np.linspace(*self.vpp_range, amplitude_levels)
            freqs = np.linspace(*self.freq_range_hz, frequency_levels)
            table = [off[0]]
            for i in range(n):
                for a in amps:
                    for f in freqs:
                        d = off[0].copy()
                        d[i] = (f, a)
                        table.append(d)
            return np.stack(table)
        table = np.repeat(off, n + 1, axis=0)
        for i in range(n):
            table[i + 1, i, 1] = self.drive_vpp
        return table

    def action_index(self, action: Any) -> int:
        """The index of a discrete action; ValueError for anything that is not an integer.

        Accepted: Python ints, numpy integer scalars and integer arrays holding one value
        (0-d or shape (1,)). Refused, naming the action and the space: floats (3.7, and
        3.0 too, as ``gymnasium.spaces.Discrete.contains`` does), bools (True is not an
        action index), strings, None and arrays of several values.
        """
        n = len(self.table)
        arr = None if isinstance(action, str | bytes) else np.asarray(action)
        if arr is None or arr.size != 1 or arr.dtype.kind not in "iu":
            if arr is None or arr.dtype.kind not in "biuf":
                kind = f"a {type(action).__name__}"
            elif arr.size != 1:
                kind = f"{arr.size} values"
            else:
                kind = "a bool" if arr.dtype.kind == "b" else "a float"
            raise ValueError(f"action {action!r} is {kind}, not an integer action of "
                             f"Discrete({n}): give one int in 0..{n - 1}")
        return int(arr.reshape(()))

    def to_drive(self, action: Any) -> np.ndarray:
        """The (n_pzt, 2) drive of (frequency Hz, Vpp) that an action commands."""
        if self.action_type != "continuous":
            a = self.action_index(action)
            if not 0 <= a < len(self.table):
                raise ValueError(f"action {a} outside Discrete({len(self.table)})")
            return self.table[a]
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        n = self.n_pzt
        if a.shape != (2 * n,) or not np.isfinite(a).all():
            raise ValueError(f"continuous action must be {2 * n} finite values in [-1, 1] "
                             f"(frequency, amplitude per PZT), got {a}")
        a = np.clip(a, -1, 1).reshape(n, 2)
        f_lo, f_hi = self.freq_range_hz
        drive = np.empty((n, 2))
        drive[:, 0] = f_lo + (a[:, 0] + 1) / 2 * (f_hi - f_lo)
        drive[:, 1] = (a[:, 1] + 1) / 2 * self.vpp_range[1]
        if self.exclusive:
            keep = int(np.argmax(drive[:, 1]))
            amp = drive[keep, 1]
            drive[:, 1] = 0.0
            drive[keep, 1] = amp
        return drive


def single_pzt(drive: np.ndarray) -> tuple[int, float, float]:
    """(pzt 1..n or 0 = off, frequency, Vpp) of an exclusive drive (the strongest PZT)."""
    i = int(np.argmax(drive[:, 1]))
    vpp = float(drive[i, 1])
    if vpp <= 0:
        return 0, float(drive[i, 0]), 0.0
    return i + 1, float(drive[i, 0]), vpp
