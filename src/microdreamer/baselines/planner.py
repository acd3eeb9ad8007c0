"""Geodesic planner: a one-step model-predictive controller on the geodesic distance field.

It proves each layout is solvable with the given physics and is the best controller
before the agent trains. It reads only privileged state: the environment's layout,
target, physics parameters, known flow field and current swarm state (position, radius,
the commands still in flight), never the images, and it never changes the env.

Why predictive rather than "steer along the path": on the bench's calibration one agent
step of the strongest PZTs moves the swarm farther than a maze corridor is wide, the
commands act only after the latency (more than one agent step), and the push comes in
bursts. A controller that aims along the path and picks the closest drift overshoots
into walls, oscillates at corners and stalls in corners. Predicting where each action
ends, with the wall rule, the latency, bursts and flow, and scoring that end on the
geodesic field with a wall margin avoids all of these.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np

from ..envs import MicroRobotEnv
from ..layouts import Layout, continue_field
from ..physics import brenner_normal, faxen_parallel


@lru_cache(maxsize=64)
def _burst_scenarios(shape: float, frames: int) -> tuple[tuple[float, float], ...]:
    """(scale, weight) of a weak, a typical and a strong step of a held command.

    The physics multiplies each frame's push by ``J ~ Gamma(k, 1/k)`` (mean 1), so the
    mean push over ``frames`` frames is ``Gamma(k frames, 1/(k frames))``. Its three
    tertiles' conditional means (they average to exactly 1) stand for the outcomes, so a
    command is judged by the overshoot of a strong burst too, not by the mean move alone.
    """
    if shape <= 0:
        return ((1.0, 1.0),)
    from scipy.special import gammainc, gammaincinv

    k = shape * frames
    cuts = [gammaincinv(k, q) for q in (1 / 3, 2 / 3)]  # tertiles of Gamma(k, 1/k), times k
    # E[X; X < q] = F_{k+1}(q) for a Gamma of mean 1.
    partial = [0.0, *(float(gammainc(k + 1, c)) for c in cuts), 1.0]
    return tuple((3.0 * (partial[i + 1] - partial[i]), 1 / 3) for i in range(3))


def _bilinear(grid: np.ndarray, x: float, y: float) -> float:
    """``grid[y, x]`` sampled bilinearly at one float position, clamped to the grid."""
    h, w = grid.shape
    x = min(max(x, 0.0), w - 1.0)
    y = min(max(y, 0.0), h - 1.0)
    x0, y0 = min(int(x), w - 2), min(int(y), h - 2)
    (a, b), (c, d) = grid[y0:y0 + 2, x0:x0 + 2].tolist()
    fx, fy = x - x0, y - y0
    top = a + (b - a) * fx
    return top + (c + (d - c) * fx - top) * fy


class _Grid:
    """A layout's clearance and wall normals as Python lists: the rollouts sample them
    thousands of times a step, and list look-ups beat numpy indexing for scalars."""

    def __init__(self, layout: Layout) -> None:
        clear = layout.clearance.astype(np.float64)
        self.layout = layout
        self.h, self.w = clear.shape
        self.rows = clear.tolist()
        gy, gx = np.gradient(clear)
        norm = np.hypot(gx, gy)
        ok = norm > 1e-9
        self.nx = np.where(ok, gx / np.where(ok, norm, 1), 0.0).tolist()
        self.ny = np.where(ok, gy / np.where(ok, norm, 1), 0.0).tolist()
        self.fields: dict[tuple, np.ndarray] = {}  # cost fields per (target, radius bucket)

    def clearance(self, x: float, y: float) -> float:
        """Bilinear clearance (px) at (x, y), sampled as the physics samples it."""
        x = min(max(x, 0.0), self.w - 1.0)
        y = min(max(y, 0.0), self.h - 1.0)
        x0, y0 = min(int(x), self.w - 2), min(int(y), self.h - 2)
        fx, fy = x - x0, y - y0
        r0, r1 = self.rows[y0], self.rows[y0 + 1]
        top = r0[x0] + (r0[x0 + 1] - r0[x0]) * fx
        return top + (r1[x0] + (r1[x0 + 1] - r1[x0]) * fx - top) * fy

    def normal(self, x: float, y: float) -> tuple[float, float]:
        """Unit vector away from the nearest wall at the nearest pixel."""
        ix = min(max(int(x + 0.5), 0), self.w - 1)
        iy = min(max(int(y + 0.5), 0), self.h - 1)
        return self.nx[iy][ix], self.ny[iy][ix]

    def free(self, x: float, y: float, dx: float, dy: float, r: float) -> bool:
        """Whether a disk of radius ``r`` can move by (dx, dy): checked every half radius,
        as the physics checks it, so that a long move cannot tunnel through a thin wall."""
        n = max(1, math.ceil(math.hypot(dx, dy) / max(0.5 * r, 0.5)))
        return all(self.clearance(x + dx * k / n, y + dy * k / n) >= r for k in range(n, 0, -1))


@dataclass
class GeodesicPlanner:
    """Model-predictive controller on the geodesic distance field (privileged state).

    Each step it predicts, for every candidate action, where the swarm will be once the
    commands still in flight (the bench latency) and then the candidate have acted, and
    picks the action with the lowest expected cost there. The prediction is the physics'
    mean motion: the calibrated per-PZT drift and bias, the known flow field, the wall
    mobility and the wall rule (try, half, slide: a collision), without the random
    motion, in three burst scenarios (weak, typical, strong). The cost is the geodesic
    distance to the target for a swarm ``wall_margin`` larger than the current one, plus
    ``wall_cost`` per px inside that margin, plus ``collision_cost`` swarm radii per
    colliding frame, minus ``reach_bonus`` target radii where the swarm ends on the
    target. Without progress on the field for ``patience`` steps the margin's weight
    drops to a tenth for ``escape_steps`` steps, renewed while there is still none (a gap
    it must hug a wall to pass, the slow lane beside the wall in a flow).

    Args:
        wall_margin: clearance the path keeps from the walls, in swarm radii.
        wall_cost: cost (px of path) per px the swarm ends inside the margin.
        collision_cost: cost (swarm radii of path) per predicted colliding frame.
        reach_bonus: bonus (target radii) for a predicted end inside the target.
        patience: steps without progress (half a swarm radius) before escaping.
        escape_steps: steps the relaxed margin lasts.
        amplitude_levels: amplitudes (over ``vpp_range``) tried per PZT for
            ``continuous`` actions; ``discrete`` and ``levels`` try every action.
        flow_aware: predict the drift of the env's known flow field (off: ablation).
    """

    wall_margin: float = 0.5
    wall_cost: float = 6.0
    collision_cost: float = 3.0
    reach_bonus: float = 2.0
    patience: int = 8
    escape_steps: int = 20
    amplitude_levels: int = 4
    flow_aware: bool = True
    _grids: dict = field(default_factory=dict, repr=False, compare=False)
    _memory: dict = field(default_factory=dict, repr=False, compare=False)

    def act(self, env: MicroRobotEnv) -> int | np.ndarray:
        """The action for the env's current state (reads it, never changes it)."""
        grid = self._grid(env.layout)
        s, phys = env.state, env.physics
        r_px = max(s.radius_um / env.layout.um_per_px, 0.5)
        cost = self._cost_field(env, grid, r_px)
        wall_w = self.wall_cost * (0.1 if self._escaping(env, cost, r_px) else 1.0)
        col_w = self.collision_cost * r_px
        r_safe = r_px * (1 + self.wall_margin)
        tx, ty = float(env.target[0]), float(env.target[1])
        reach = env.target_radius_px
        candidates = self._candidates(env)
        queue = self._queue(env)
        t_act = s.t + len(queue) * phys.dt  # when a command given now starts to act
        totals = [0.0] * len(candidates)
        for scale, weight in _burst_scenarios(float(phys.cfg.burst_shape), env.frame_skip):
            x, y, _ = self._rollout(env, grid, s.x, s.y, s.t, queue, scale, r_px)
            for i, (_, vel) in enumerate(candidates):
                ex, ey, hits = self._rollout(env, grid, x, y, t_act, [vel] * env.frame_skip,
                                             scale, r_px)
                c = (_bilinear(cost, ex, ey) + col_w * hits
                     + wall_w * max(0.0, r_safe - grid.clearance(ex, ey)))
                if math.hypot(ex - tx, ey - ty) <= 0.8 * reach:
                    c -= self.reach_bonus * reach
                totals[i] += weight * c
        return candidates[int(np.argmin(totals))][0]

    # ------------------------------------------------------------------ cost
    def _grid(self, layout: Layout) -> _Grid:
        """The layout's sampling grids, built once per layout."""
        entry = self._grids.get(id(layout))
        if entry is None or entry.layout is not layout:
            if len(self._grids) >= 4:
                self._grids.clear()
            entry = self._grids[id(layout)] = _Grid(layout)
        return entry

    def _cost_field(self, env: MicroRobotEnv, grid: _Grid, r_px: float) -> np.ndarray:
        """Geodesic distance (px) to the target, cached per target and radius bucket.

        Solved for the current swarm radius (in 10% buckets: the swarm grows and shrinks,
        and a grown one may no longer pass a gap) plus ``wall_margin``, halved and then
        dropped where that cuts off the target or the swarm's channel; continued into
        the margin band and the walls by the distance to the field's nearest pixel, so
        that every predicted position has a finite cost.
        """
        nominal = env.physics_cfg.radius_um / env.layout.um_per_px
        bucket = round(math.log(r_px / nominal) / math.log(1.1))
        tx, ty = float(env.target[0]), float(env.target[1])
        key = (round(tx, 1), round(ty, 1), bucket)
        found = grid.fields.get(key)
        if found is not None:
            return found
        r_q = nominal * 1.1 ** bucket
        x, y = env.state.x, env.state.y
        best = None
        for margin in (self.wall_margin, 0.5 * self.wall_margin, 0.0):
            raw = env.layout.distance_field(env.target, r_q * (1 + margin))
            if not np.isfinite(raw).any():
                continue
            best, iy, ix = continue_field(raw)
            # A blocked target makes the field end short of it (at the nearest free cell).
            ok = True
            for px, py, tol in ((tx, ty, 0.5 * env.target_radius_px),
                                (x, y, r_q * (1 + margin) + 2.0)):
                cy = min(max(int(round(py)), 0), grid.h - 1)
                cx = min(max(int(round(px)), 0), grid.w - 1)
                ok = ok and math.hypot(ix[cy, cx] - px, iy[cy, cx] - py) <= tol
            if ok:
                break
        if best is None:  # nothing reachable at all: the straight line
            ys, xs = np.mgrid[0:grid.h, 0:grid.w]
            out = np.hypot(xs - tx, ys - ty)
        else:
            out = best
        if len(grid.fields) >= 128:
            grid.fields.clear()
        grid.fields[key] = out
        return out

    def _escaping(self, env: MicroRobotEnv, cost: np.ndarray, r_px: float) -> bool:
        """Whether the wall margin is relaxed now: after ``patience`` steps in which the
        swarm got no closer (by half a radius) on the field, for ``escape_steps``."""
        d = _bilinear(cost, env.state.x, env.state.y)
        mem = self._memory.get(id(env))
        if mem is None or env.steps == 0 or env.steps <= mem["steps"]:  # a new episode
            if len(self._memory) >= 64:
                self._memory.clear()
            self._memory[id(env)] = {"best": d, "since": 0, "escape": 0, "steps": env.steps}
            return False
        mem["steps"] = env.steps
        if d < mem["best"] - 0.5 * r_px:
            mem["best"], mem["since"] = d, 0
        else:
            mem["since"] += 1
        if mem["escape"] == 0 and mem["since"] >= self.patience:
            mem["escape"], mem["since"], mem["best"] = self.escape_steps, 0, d
        if mem["escape"]:
            mem["escape"] -= 1
            return True
        return False

    # ------------------------------------------------------------------ model
    def _candidates(self, env: MicroRobotEnv) -> list[tuple[Any, tuple[float, float]]]:
        """(action, drift px/s at the current radius) of every action tried.

        ``continuous``: off, and each PZT alone at ``amplitude_levels`` amplitudes within
        the hardware's ``vpp_range`` (the bench clamps below it) at the reference
        frequency; the other PZTs at amplitude -1 (0 Vpp), so ``exclusive`` keeps it.
        """
        phys, radius = env.physics, env.state.radius_um
        if env.action_type != "continuous":
            return [(a, phys.drive_velocity_px(env.action_to_drive(a), radius))
                    for a in range(env.action_space.n)]
        cfg = phys.cfg
        (f_lo, f_hi), vpp_max = cfg.freq_range_hz, cfg.vpp_range[1]
        off = -np.ones((cfg.n_pzt, 2), np.float32)
        off[:, 0] = 2 * (cfg.freq_ref_hz - f_lo) / (f_hi - f_lo) - 1
        out: list = [(off.reshape(-1), (0.0, 0.0))]
        for i in range(cfg.n_pzt):
            for vpp in np.linspace(*cfg.vpp_range, self.amplitude_levels):
                action = off.copy()
                action[i, 1] = 2 * vpp / vpp_max - 1
                action = action.reshape(-1)
                out.append((action, phys.drive_velocity_px(env.action_to_drive(action),
                                                           radius)))
        return out

    @staticmethod
    def _queue(env: MicroRobotEnv) -> list[tuple[float, float] | None]:
        """Drift (px/s; None: no drive yet) of each frame before a new command acts: the
        physics delays every drive by ``latency_frames``, so the frames ahead run the
        commands in flight (none at the start of an episode)."""
        s, phys = env.state, env.physics
        queue: list = [None] * (phys.cfg.latency_frames - len(s.pending))
        return queue + [phys.drive_velocity_px(d, s.radius_um) for d in s.pending]

    def _rollout(self, env: MicroRobotEnv, grid: _Grid, x: float, y: float, t: float,
                 vels: list, scale: float, r: float) -> tuple[float, float, int]:
        """Mean motion of a swarm of radius ``r`` px over one frame per drift in ``vels``
        (pushes times ``scale``): where it ends and how many frames collide.

        Mirrors :meth:`SwarmPhysics.step` without its random motion: the flow's drift at
        time ``t`` is added to the push, the wall mobility slows both, and a move that is
        blocked in full and at half is a collision and slides along the wall.
        """
        phys = env.physics
        cfg, dt = phys.cfg, phys.dt
        flow = env.flow if self.flow_aware and cfg.flow_speed_um_s else None
        hits = 0
        for vel in vels:
            vx, vy = (0.0, 0.0) if vel is None else (vel[0] * scale, vel[1] * scale)
            if flow is not None:
                speed = cfg.flow_speed_um_s * (1 + cfg.flow_pulse_amplitude * math.sin(
                    2 * math.pi * cfg.flow_pulse_hz * t))
                fx, fy = flow.at(x, y)
                k = cfg.flow_coupling * speed / env.layout.um_per_px
                vx, vy = vx + fx * k, vy + fy * k
            t += dt
            if not (vx or vy):
                continue
            nx, ny = grid.normal(x, y)
            if cfg.wall_mobility and (nx or ny):
                gap = (grid.clearance(x, y) - r) / r
                vn = vx * nx + vy * ny
                par = faxen_parallel(gap)
                nor = brenner_normal(gap) if vn < 0 else par
                vx = (vx - vn * nx) * par + vn * nor * nx
                vy = (vy - vn * ny) * par + vn * nor * ny
            dx, dy = vx * dt, vy * dt
            if grid.free(x, y, dx, dy, r):
                x, y = x + dx, y + dy
                continue
            if grid.free(x, y, dx / 2, dy / 2, r):
                x, y = x + dx / 2, y + dy / 2
                continue
            hits += 1
            mx, my = grid.normal(x + dx, y + dy)
            if not (mx or my):
                mx, my = nx, ny
            dn = dx * mx + dy * my
            if dn < 0:  # drop the component into the wall: slide along it
                dx, dy = dx - dn * mx, dy - dn * my
            if grid.free(x, y, dx, dy, r):
                x, y = x + dx, y + dy
            elif grid.free(x, y, dx / 2, dy / 2, r):
                x, y = x + dx / 2, y + dy / 2
        return x, y, hits


def run_planner(env: MicroRobotEnv, episodes: int = 20, seed: int = 0,
                planner: GeodesicPlanner | None = None,
                record: bool = False) -> dict:
    """Run the planner for ``episodes``; return success rate, returns, lengths, frames.

    A thin caller of :func:`microdreamer.evaluation.evaluate_policy` (the same loop and
    metrics as every other controller), with the key names ``microdreamer plan`` writes.
    ``record`` keeps the processed frames of the first episode (for a GIF).
    """
    from ..evaluation import evaluate_policy
    from .simple import PlannerPolicy

    r = evaluate_policy(env, PlannerPolicy(planner), episodes=episodes, seed=seed,
                        record_frames=record)
    return {"success_rate": r["success_rate"], "mean_return": r["return"],
            "mean_length": r["length"], "mean_collisions": r["collisions"],
            "steps_to_target": r["steps_to_target"], "path_efficiency": r["path_efficiency"],
            "episodes": episodes, "frames": r["frames"]}
