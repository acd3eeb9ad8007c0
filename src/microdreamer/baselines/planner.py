"""Geodesic planner: follow the distance field downhill with proportional control.

It proves each layout is solvable with the given physics and is the best controller
before the agent trains. It reads only the environment's layout, target and current
position (privileged state), never the images.

At each step the planner looks at the geodesic distance field of the target, finds the
direction of steepest descent a few swarm radii ahead (a look-ahead point on the path),
turns it into a desired velocity (proportional to the remaining distance, saturated),
and picks the discrete action whose *calibrated* drift (the physics' per-PZT gains and
bias, scaled by drive) best matches it. For continuous actions it drives the PZT whose
drift best aligns, with amplitude from the proportional law.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..envs import MicroRobotEnv


@dataclass
class GeodesicPlanner:
    """Proportional controller on the geodesic distance field.

    Args:
        lookahead_radii: how far ahead on the path to aim, in swarm radii.
        gain: proportional gain (1/s): desired speed = gain * remaining distance.
        wall_margin: extra clearance (in radii) the aim point keeps from the walls.
    """

    lookahead_radii: float = 3.0
    gain: float = 2.0
    wall_margin: float = 0.5

    def act(self, env: MicroRobotEnv) -> int | np.ndarray:
        """The action for the env's current state."""
        layout = env.layout
        x, y = self._predicted_position(env)
        # Fields for the nominal swarm radius (cached per target), not the current one.
        nominal = env.physics_cfg.radius_um / layout.um_per_px
        field = layout.distance_field(env.target, nominal * (1 + self.wall_margin))
        if not np.isfinite(field[int(round(y)), int(round(x))]):
            field = layout.distance_field(env.target, nominal)
        aim = self._aim_point(field, x, y, env)
        dx, dy = aim[0] - x, aim[1] - y
        remaining = math.hypot(env.target[0] - x, env.target[1] - y)
        return self._best_action(env, dx, dy, remaining, x, y)

    @staticmethod
    def _predicted_position(env: MicroRobotEnv) -> tuple[float, float]:
        """Where the commands still in flight (the bench latency) will take the swarm."""
        s, phys = env.state, env.physics
        x, y = s.x, s.y
        for drive in s.pending:
            vx, vy = phys.drive_velocity_px(drive, s.radius_um)
            nx, ny = x + vx * phys.dt, y + vy * phys.dt
            if phys._clearance(nx, ny) < s.radius_um / env.layout.um_per_px:
                break
            x, y = nx, ny
        return x, y

    def _aim_point(self, field: np.ndarray, x: float, y: float,
                   env: MicroRobotEnv) -> np.ndarray:
        """Walk downhill on the field for ``lookahead`` px, 8-neighbour steps."""
        h, w = field.shape
        cx = min(max(int(round(x)), 0), w - 1)
        cy = min(max(int(round(y)), 0), h - 1)
        steps = max(1, int(self.lookahead_radii * env.radius_px))
        for _ in range(steps):
            best = field[cy, cx]
            nxt = None
            for oy in (-1, 0, 1):
                for ox in (-1, 0, 1):
                    ny, nx = cy + oy, cx + ox
                    if 0 <= ny < h and 0 <= nx < w and field[ny, nx] < best:
                        best, nxt = field[ny, nx], (nx, ny)
            if nxt is None:
                break
            cx, cy = nxt
        if math.hypot(env.target[0] - x, env.target[1] - y) < steps:
            return np.asarray(env.target, dtype=np.float64)
        return np.array([cx, cy], dtype=np.float64)

    def _best_action(self, env: MicroRobotEnv, dx: float, dy: float, remaining: float,
                     x: float, y: float) -> int | np.ndarray:
        """The action towards (dx, dy) from the predicted position (x, y)."""
        norm = math.hypot(dx, dy)
        if norm < 1e-9:
            return 0 if env.action_type != "continuous" else np.zeros(env.action_space.shape,
                                                                      np.float32)
        ux, uy = dx / norm, dy / norm
        desired = min(self.gain * remaining, 1e9)  # px/s
        phys = env.physics
        radius = env.state.radius_um
        if env.action_type == "continuous":
            n = env.physics_cfg.n_pzt
            f_ref = phys.cfg.freq_ref_hz
            best_i, best_score = 0, -np.inf
            for i in range(n):
                drive = np.zeros((n, 2))
                drive[:, 0] = f_ref
                drive[i, 1] = phys.cfg.vpp_ref
                vx, vy = phys.drive_velocity_px(drive, radius)
                score = (vx * ux + vy * uy) / max(math.hypot(vx, vy), 1e-9)
                if score > best_score:
                    best_i, best_score, speed = i, score, math.hypot(vx, vy)
            vpp_max = phys.cfg.vpp_range[1]
            vpp = min(vpp_max, phys.cfg.vpp_ref * math.sqrt(max(desired / max(speed, 1e-9),
                                                                 0.05)))
            action = -np.ones((n, 2), np.float32)
            f_lo, f_hi = phys.cfg.freq_range_hz
            action[:, 0] = 2 * (f_ref - f_lo) / (f_hi - f_lo) - 1
            action[best_i, 1] = 2 * vpp / vpp_max - 1
            return action.reshape(-1)
        drifts = [phys.drive_velocity_px(env.action_to_drive(a), radius)
                  for a in range(env.action_space.n)]
        vmax = max(math.hypot(vx, vy) for vx, vy in drifts)
        speed = min(desired, vmax)
        # The action whose calibrated drift is closest to the desired velocity, among those
        # whose move over the next step keeps clear of the walls (the fast PZTs cross much
        # of a corridor in one step, so aiming alone overshoots into the walls).
        reach = phys.dt * env.frame_skip
        free_r = radius / env.layout.um_per_px
        errors = np.array([math.hypot(vx - ux * speed, vy - uy * speed) for vx, vy in drifts])
        blocked = np.array([min(phys._clearance(x + vx * reach * k / 4, y + vy * reach * k / 4)
                                for k in range(1, 5)) < free_r for vx, vy in drifts])
        moving = np.array([math.hypot(vx, vy) > 1e-9 for vx, vy in drifts])
        if (moving & ~blocked).any():  # else (a tight spot) keep the plain best
            errors = np.where(blocked, np.inf, errors)
        return int(np.argmin(errors))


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
