"""The bench as a Gymnasium env: the paper's Algorithm 1 on camera frames and real PZTs.

``gymnasium.make("microdreamer/Bench-v0", config="bench.yaml", twin=False)`` gives an env
with the observation and action spaces of the simulated envs (same ``action_type``,
``drive_vpp``, ``drive_freq_hz`` keywords), so a policy trained in simulation runs here
unchanged, and ``microdreamer train`` (sync or parallel) trains on it as on any env.

One step (Algorithm 1): the action becomes a PZT drive (:class:`~microdreamer.actions.
ActionMap`, the simulator's own mapping; optionally the lab's amplitude rule from the
cluster size) sent through the PZT driver; then ``frame_skip`` camera frames are read and
each goes through the vision pipeline (detection against the area threshold, CSRT
tracking with re-detection, the processed 64x64 view). The reward is the simulator's:
``alpha`` and terminate at the target, ``-beta`` on a collision (the tracked cluster
reaching a wall; optionally terminating), else the distance reward (geodesic distance
through the segmented channel). The episode truncates at ``max_steps``; when the robot
is lost for ``safety.lost_frames`` frames the outputs go off and the episode truncates.

Between episodes the PZTs go off and the reset routine brings the robot back
(``env.reset``: ``planner`` drives it to the nearest start along the channel; ``operator``
waits until it is detected near a start; ``none`` starts where it is), then a target is
drawn as in simulation.

``info`` holds ``is_success``, ``distance``, ``steps``, ``collided``, ``lost``,
``latency_ms`` (from the previous step's last frame to this step's command: the
pipeline, the policy and the replay write), ``pzt``, ``vpp``, ``freq_hz``.
Every step of a training run reaches its replay on disk before the next action is sent
(the collector writes the step before it asks the policy for the next action).
"""

from __future__ import annotations

import logging
import math
import re
import time
from pathlib import Path
from typing import Any

import cv2
import gymnasium as gym
import numpy as np

from microdreamer.actions import ActionMap, single_pzt
from microdreamer.layouts import Layout
from microdreamer.physics import PhysicsConfig, SwarmPhysics
from microdreamer.rewards import RewardConfig, navigation_reward
from microdreamer.vision.detect import DetectorConfig
from microdreamer.vision.pipeline import Calibration, Observation, Pipeline
from microdreamer.vision.track import Status

from . import session as session_mod
from .config import BenchConfig, VppRule, bench_config, load_bench_config
from .session import Bench, BenchError, build_layout

log = logging.getLogger(__name__)


def _segment_layout(bench: Bench) -> Layout:
    """Segment the chip from one camera frame (``env.layout: segment``)."""
    from microdreamer.vision.segment import segment

    frame, _ = bench.camera.read()
    pts = None if bench.config.env.segment_points is None else \
        np.asarray(bench.config.env.segment_points, np.float32)
    seg = segment(frame, pts)
    return seg.to_layout(um_per_px=_camera_um_per_px(bench), name="bench")


def _camera_um_per_px(bench: Bench) -> float:
    return float(getattr(bench.camera, "um_per_px", None) or bench.config.camera.um_per_px)


class BenchEnv(gym.Env):
    """Algorithm 1 on a bench (see the module docstring).

    Args:
        config: a :class:`BenchConfig`, a bench YAML path or its mapping.
        twin: run on the digital twin (the simulator behind the same drivers).
        video_dir: write an annotated video of every episode here (None: no videos).
        overrides: dotted keys of the bench YAML (``env.max_steps``: 200).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 8}

    def __init__(self, config: BenchConfig | str | dict, twin: bool = False,
                 video_dir: str | None = None, overrides: dict | None = None,
                 render_mode: str | None = "rgb_array") -> None:
        super().__init__()
        if isinstance(config, BenchConfig):
            cfg = config
        elif isinstance(config, dict):
            cfg = bench_config(config, twin=twin)
        else:
            cfg = load_bench_config(config, twin=twin, overrides=overrides)
        self.cfg, self.twin, self.render_mode = cfg, bool(twin), render_mode
        e = cfg.env
        physics = PhysicsConfig()
        self.actions = ActionMap(e.action_type, cfg.limits.n_pzt, e.drive_vpp, e.drive_freq_hz,
                                 (physics.vpp_range[0], cfg.limits.vpp[1]), cfg.limits.freq_hz,
                                 e.amplitude_levels, e.frequency_levels, exclusive=True)
        self.action_space = self.actions.space
        self.observation_space = gym.spaces.Dict({
            "image": gym.spaces.Box(0, 255, (e.obs_size, e.obs_size, 3), np.uint8),
            "agent_xy": gym.spaces.Box(0.0, 1.0, (2,), np.float32),
            "target_xy": gym.spaces.Box(0.0, 1.0, (2,), np.float32),
        })
        self.reward_cfg = RewardConfig(**e.reward)
        self.vpp_rule = VppRule(**e.vpp_rule) if e.vpp_rule is not None else None
        self.video_dir = Path(video_dir) if video_dir and e.video else None
        self.bench: Bench | None = session_mod.acquire(cfg, self.twin)
        try:
            self._setup_layout()
        except BaseException:
            self.close()
            raise
        self.episode = 0
        self.steps = 0
        self.latencies_ms: list[float] = []
        self._obs: Observation | None = None
        self._t_frame = None
        self._writer = None
        self._trail: list[tuple[float, float]] = []
        self._in_contact = False
        # Optional per-frame hook of ``step``: called as ``frame_hook(obs, pzt, freq_hz,
        # vpp)`` for every camera frame a step reads (the applied drive), e.g. by
        # ``bench sweep``'s recorder (bench/sweep.py). None: no hook.
        self.frame_hook = None

    # ------------------------------------------------------------------ set-up
    def _setup_layout(self) -> None:
        bench, e = self.bench, self.cfg.env
        if bench.layout is None:
            if e.layout == "segment":
                bench.layout = _segment_layout(bench)
            elif bench.twin and (self.cfg.twin.layout in (None, e.layout)):
                bench.layout = bench.world.layout
            else:
                bench.layout = build_layout(e.layout, e.layout_kwargs)
        self.layout = layout = bench.layout
        um = _camera_um_per_px(bench)
        self.pipeline = Pipeline(layout, Calibration(um_per_px=um),
                                 frame_size=bench.camera.frame_size,
                                 detector_config=DetectorConfig(area_threshold=e.area_threshold,
                                                                **e.detector),
                                 target_radius_px=e.target_radius_um / layout.um_per_px)
        # The nominal physics of the chip: the PZTs' drift directions for the reset
        # routine and for telling a push into a wall from resting against it.
        self.model = SwarmPhysics(layout, PhysicsConfig(n_pzt=self.cfg.limits.n_pzt))
        h, w = layout.shape
        self._size = np.array([w, h], np.float64)
        self._diag = math.hypot(w, h)
        self.target_radius_px = e.target_radius_um / layout.um_per_px
        self.nominal_radius_px = PhysicsConfig().radius_um / layout.um_per_px
        self.target = np.asarray(layout.targets[0], np.float64)
        self._field = None

    # ------------------------------------------------------------------ helpers
    def _require(self) -> Bench:
        if self.bench is None:
            raise BenchError("the bench env is closed")
        return self.bench

    def _fail(self, what: str, err: BaseException) -> BenchError:
        """Outputs off, the episode's video closed; a BenchError that says what happened."""
        bench = self.bench
        msg = f"{what}: {err}"
        if bench is not None:
            bench.guard.shutdown(msg)
        self._close_video()
        return BenchError(f"bench stopped, outputs off: {msg}")

    def _send(self, pzt: int, freq_hz: float, vpp: float) -> tuple[int, float, float]:
        bench = self._require()
        try:
            applied = bench.driver.set(pzt, freq_hz, vpp)
        except Exception as err:
            raise self._fail(f"PZT {pzt} at {freq_hz:.4g} Hz, {vpp:.3g} Vpp", err) from err
        bench.guard.armed(applied[0] != 0)
        return applied

    def _off(self) -> None:
        bench = self._require()
        try:
            bench.driver.off()
        except Exception as err:
            raise self._fail("switching the PZTs off", err) from err
        bench.guard.armed(False)

    def _frame(self) -> Observation:
        bench = self._require()
        try:
            frame, _ = bench.camera.read()
        except Exception as err:
            raise self._fail("camera", err) from err
        # When the frame reached us (a replayed camera's own timestamps are media time).
        self._t_frame = time.monotonic()
        obs = self.pipeline.process(frame)
        self._write_video(frame, obs)
        return obs

    def _radius_px(self, obs: Observation) -> float:
        if obs.area > 0:
            return math.sqrt(obs.area / math.pi) * self.pipeline.mask_per_frame_px
        return self.nominal_radius_px

    def _distance(self, xy: np.ndarray) -> float:
        d = math.hypot(xy[0] - self.target[0], xy[1] - self.target[1])
        if self._field is not None:
            h, w = self._field.shape
            g = float(self._field[min(max(int(xy[1] + 0.5), 0), h - 1),
                                  min(max(int(xy[0] + 0.5), 0), w - 1)])
            d = g if math.isfinite(g) else d
        return d / self._diag

    def _wall_contact(self, xy: np.ndarray, r: float, pzt: int) -> tuple[bool, bool]:
        """(in contact with a wall, the commanded drift pushes into it)."""
        clear = self.layout.clearance
        h, w = clear.shape
        ix, iy = min(max(int(round(xy[0])), 1), w - 2), min(max(int(round(xy[1])), 1), h - 2)
        contact = clear[iy, ix] < self.cfg.env.collision_clearance * r
        if not contact or pzt == 0:
            return bool(contact), False
        nx = clear[iy, ix + 1] - clear[iy, ix - 1]
        ny = clear[iy + 1, ix] - clear[iy - 1, ix]
        drive = np.zeros((self.cfg.limits.n_pzt, 2))
        drive[:, 0] = self.cfg.env.drive_freq_hz
        drive[pzt - 1, 1] = self.cfg.env.drive_vpp
        vx, vy = self.model.drive_velocity_px(drive, self.model.cfg.radius_um)
        return True, bool(vx * nx + vy * ny < 0)

    def _env_obs(self, obs: Observation) -> dict[str, np.ndarray]:
        return {"image": obs.image, "agent_xy": np.clip(obs.agent_xy, 0, 1),
                "target_xy": np.clip(obs.target_xy, 0, 1)}

    def _vpp(self, vpp: float) -> float:
        rule, obs = self.vpp_rule, self._obs
        if rule is None or vpp <= 0 or obs is None or obs.area <= 0:
            return vpp
        return float(np.clip(math.sqrt(obs.area) + rule.offset, rule.vpp_min, rule.vpp_max))

    # ------------------------------------------------------------------ reset routine
    def _find_robot(self) -> Observation:
        """Frames until the robot is detected (outputs off), up to ``reset_timeout_s``."""
        e = self.cfg.env
        t0 = time.monotonic()
        n = 0
        while True:
            obs = self._frame()
            n += 1
            if obs.robot_mask_xy is not None:
                return obs
            waited = time.monotonic() - t0
            limit_frames = e.reset_timeout_s * (self.cfg.camera.fps or 33.0)
            if waited > e.reset_timeout_s or (self.twin and n > limit_frames):
                raise self._fail("reset", RuntimeError(
                    f"no robot detected in {n} frames ({waited:.0f} s): check the focus, "
                    f"the lighting and env.area_threshold ({e.area_threshold} px)"))

    def _near_start(self, xy: np.ndarray) -> tuple[np.ndarray, float]:
        starts = np.asarray(self.layout.starts, np.float64)
        d = np.hypot(*(starts - xy).T)
        i = int(np.argmin(d))
        return starts[i], float(d[i] * self.layout.um_per_px)

    def _homing_pzt(self, xy: np.ndarray, field: np.ndarray) -> int:
        """The PZT whose nominal drift best follows the channel downhill to the start."""
        h, w = field.shape
        cx, cy = min(max(int(round(xy[0])), 0), w - 1), min(max(int(round(xy[1])), 0), h - 1)
        for _ in range(max(1, int(3 * self.nominal_radius_px))):
            best, nxt = field[cy, cx], None
            for oy in (-1, 0, 1):
                for ox in (-1, 0, 1):
                    ny, nx = cy + oy, cx + ox
                    if 0 <= ny < h and 0 <= nx < w and field[ny, nx] < best:
                        best, nxt = field[ny, nx], (nx, ny)
            if nxt is None:
                break
            cx, cy = nxt
        dx, dy = cx - xy[0], cy - xy[1]
        if math.hypot(dx, dy) < 1e-6:
            return 0
        scores = []
        for p in range(1, self.cfg.limits.n_pzt + 1):
            drive = np.zeros((self.cfg.limits.n_pzt, 2))
            drive[:, 0] = self.cfg.env.drive_freq_hz
            drive[p - 1, 1] = self.cfg.env.drive_vpp
            vx, vy = self.model.drive_velocity_px(drive, self.model.cfg.radius_um)
            scores.append((vx * dx + vy * dy) / max(math.hypot(vx, vy) * math.hypot(dx, dy),
                                                    1e-9))
        return int(np.argmax(scores)) + 1

    def _reset_routine(self, obs: Observation) -> Observation:
        e, bench = self.cfg.env, self._require()
        xy = obs.robot_mask_xy
        start, dist_um = self._near_start(xy)
        if e.reset == "none" or dist_um <= e.start_radius_um:
            return obs
        if e.reset == "operator":
            if bench.twin:  # the twin's operator puts the swarm at the start
                bench.world.place(start)
                self.pipeline.reset()
                return self._find_robot()
            log.warning("bench: move the robot to a start (nearest %s px, %.0f um away)",
                        np.round(start).tolist(), dist_um)
            t0 = time.monotonic()
            while dist_um > e.start_radius_um:
                if time.monotonic() - t0 > e.reset_timeout_s:
                    raise self._fail("reset", RuntimeError(
                        f"the operator did not bring the robot within {e.start_radius_um} um "
                        f"of a start in {e.reset_timeout_s:.0f} s"))
                obs = self._frame()
                if obs.robot_mask_xy is not None:
                    start, dist_um = self._near_start(obs.robot_mask_xy)
            return obs
        field = self.layout.distance_field(start, self.nominal_radius_px)
        for _ in range(e.reset_steps):
            pzt = self._homing_pzt(xy, field)
            self._send(pzt, e.drive_freq_hz, e.drive_vpp)
            for _ in range(e.frame_skip):
                obs = self._frame()
            if obs.robot_mask_xy is None:
                self._off()
                obs = self._find_robot()
            xy = obs.robot_mask_xy
            if math.hypot(*(xy - start)) * self.layout.um_per_px <= e.start_radius_um:
                break
        self._off()
        return obs

    def _sample_target(self, xy: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        e, layout = self.cfg.env, self.layout
        r = self.nominal_radius_px
        labels, _ = layout.component_of(r)
        ix, iy = int(round(xy[0])), int(round(xy[1]))
        h, w = labels.shape
        lab = labels[min(max(iy, 0), h - 1), min(max(ix, 0), w - 1)]
        if e.target_mode == "layout":
            t = np.asarray(layout.targets, np.float64)
            same = labels[np.clip(np.round(t[:, 1]).astype(int), 0, h - 1),
                          np.clip(np.round(t[:, 0]).astype(int), 0, w - 1)] == lab
            far = np.hypot(*(t - xy).T) > 2 * self.target_radius_px
            pool = t[same & far] if (same & far).any() else t[far] if far.any() else t
            return pool[rng.integers(len(pool))]
        ys, xs = np.nonzero(labels == lab) if lab else np.nonzero(labels)
        d_um = np.hypot(xs - xy[0], ys - xy[1]) * layout.um_per_px
        lo, hi = e.target_distance_um
        ok = (d_um >= lo) & (d_um <= hi)
        if not ok.any():
            ok = d_um >= d_um.max() * 0.5
        i = rng.choice(np.flatnonzero(ok))
        return np.array([xs[i], ys[i]], np.float64)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """PZTs off, find the robot, bring it back (reset routine), draw a target."""
        super().reset(seed=seed)
        bench = self._require()
        with bench.lock:
            bench.owner = self
            self._close_video()
            self._off()
            self.pipeline.reset()
            self.pipeline.set_target(None)
            if bench.twin:
                bench.world.replenish()
            self.episode += 1
            self._open_video()
            obs = self._find_robot()
            obs = self._reset_routine(obs)
            if obs.robot_mask_xy is None:
                obs = self._find_robot()
            options = options or {}
            xy = obs.robot_mask_xy
            target = options.get("target")
            self.target = (self._sample_target(xy, self.np_random) if target is None
                           else np.asarray(target, np.float64))
            self.pipeline.set_target(self.target)
            self._field = (self.layout.distance_field(self.target, self.nominal_radius_px)
                           if self.reward_cfg.distance == "geodesic" else None)
            obs = self._frame()
            if obs.robot_mask_xy is None:
                obs = self._find_robot()
            self._obs = obs
            self._xy = obs.robot_mask_xy
            self._dist = self._distance(self._xy)
            self.steps, self._lost = 0, 0
            self._in_contact = False
            self._trail = [tuple(self._xy)]
            return self._env_obs(obs), self._info(False)

    def step(self, action):
        bench = self._require()
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        with bench.lock:
            if bench.owner is not self:
                # Another env of this process (an evaluation) took the bench for its
                # episode; this one ends here without driving anything.
                info = self._info(False)
                info["preempted"] = True
                return self._env_obs(self._obs), 0.0, False, True, info
            e = self.cfg.env
            drive = self.actions.to_drive(action)
            pzt, freq, vpp = single_pzt(drive)
            t_cmd = time.monotonic()
            if self._t_frame is not None:
                self.latencies_ms.append((t_cmd - self._t_frame) * 1e3)
            pzt, freq, vpp = self._send(pzt, freq, self._vpp(vpp))
            lost = False
            for _ in range(e.frame_skip):
                obs = self._frame()
                if self.frame_hook is not None:
                    self.frame_hook(obs, pzt, freq, vpp)
                if obs.status == Status.LOST:
                    self._lost += 1
                    if self._lost >= self.cfg.safety.lost_frames:
                        lost = True
                        break
                else:
                    self._lost = 0
            self._obs = obs
            self.steps += 1
            xy = obs.robot_mask_xy if obs.robot_mask_xy is not None else self._xy
            self._xy = xy
            self._trail.append(tuple(xy))
            contact, pushing = self._wall_contact(xy, self._radius_px(obs), pzt)
            collided = bool(obs.robot_mask_xy is not None and contact
                            and (pushing or not self._in_contact))
            self._in_contact = contact
            reached = math.hypot(xy[0] - self.target[0],
                                 xy[1] - self.target[1]) <= self.target_radius_px
            d_prev, d = self._dist, self._distance(xy)
            self._dist = d
            if lost:
                bench.guard.shutdown(f"tracking lost for {self._lost} frames")
            reward = navigation_reward(self.reward_cfg, d, d_prev, reached, collided)
            terminated = bool(reached or (collided and e.terminate_on_collision))
            truncated = bool(not terminated and (lost or self.steps >= e.max_steps))
            if terminated or truncated:
                self._off()
                self._close_video()
            info = self._info(reached)
            info.update(collided=collided, on_wall=contact, lost=lost, pzt=pzt, vpp=vpp,
                        freq_hz=freq, status=str(obs.status),
                        latency_ms=self.latencies_ms[-1] if self.latencies_ms else 0.0)
            return self._env_obs(obs), float(reward), terminated, truncated, info

    def _info(self, reached: bool) -> dict[str, Any]:
        return {"is_success": bool(reached), "distance": getattr(self, "_dist", 0.0),
                "steps": self.steps, "episode": self.episode}

    def render(self, upscale: int = 4) -> np.ndarray:
        """The processed view, upscaled, with the episode's tracked path (green)."""
        img = self._obs.image if self._obs is not None else self.pipeline.view.background
        big = np.ascontiguousarray(np.repeat(np.repeat(img, upscale, 0), upscale, 1))
        if len(self._trail) > 1:
            view = self.pipeline.view.transform.apply(np.asarray(self._trail, np.float64))
            pts = np.round(view * upscale - 0.5).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(big, [pts], False, (0, 160, 0), 1, cv2.LINE_AA)
        return big

    # ------------------------------------------------------------------ video
    def _open_video(self) -> None:
        if self.video_dir is None:
            return
        self.video_dir.mkdir(parents=True, exist_ok=True)
        w, h = self._require().camera.frame_size
        # Numbered after the folder's last video: the evaluation's env, a resumed run and
        # the collector's share the folder and must not overwrite each other.
        taken = [int(m.group(1)) for p in self.video_dir.glob("episode_*.mp4")
                 if (m := re.match(r"episode_(\d+)", p.name))]
        index = max(taken, default=0) + 1
        path = self.video_dir / f"episode_{index:05d}{'_twin' if self.twin else ''}.mp4"
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"),
                                 float(self.cfg.camera.fps or 33.0), (int(w), int(h)))
        self._writer = writer if writer.isOpened() else None
        if self._writer is None:
            log.warning("bench: cannot write the episode video %s", path)

    def _write_video(self, frame: np.ndarray, obs: Observation) -> None:
        if self._writer is None:
            return
        img = frame if frame.ndim == 3 else cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
        img = np.ascontiguousarray(img[..., :3]).copy()
        if obs.bbox is not None:
            x, y, w, h = obs.bbox
            cv2.rectangle(img, (x, y), (x + w, y + h), (255, 0, 0), 2)
        if self.pipeline.target_xy is not None:
            tx, ty = self.pipeline.mask_to_frame(self.pipeline.target_xy)
            r = max(3, int(self.target_radius_px / self.pipeline.mask_per_frame_px))
            cv2.circle(img, (int(tx), int(ty)), r, (0, 0, 255), 2)
        pzt = self._require().driver.active
        cv2.putText(img, f"ep {self.episode} step {self.steps} PZT {pzt} {obs.status}",
                    (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 140, 0), 1, cv2.LINE_AA)
        self._writer.write(img)

    def _close_video(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None

    def close(self) -> None:
        """Outputs off; the last env of the bench closes its instruments."""
        self._close_video()
        bench, self.bench = self.bench, None
        if bench is not None:
            if bench.owner is self:
                bench.owner = None
            session_mod.release(bench)
        super().close()


def make_bench_env(config: BenchConfig | str | dict | None = None, twin: bool = False,
                   video_dir: str | None = None, overrides: dict | None = None,
                   **kwargs) -> BenchEnv:
    """Entry point of ``microdreamer/Bench-v0``."""
    if config is None:
        raise ValueError("microdreamer/Bench-v0 needs config=: the bench YAML, e.g. "
                         "gymnasium.make('microdreamer/Bench-v0', config='bench.yaml', "
                         "twin=True); start from src/microdreamer/bench/configs/example.yaml")
    return BenchEnv(config, twin=twin, video_dir=video_dir, overrides=overrides, **kwargs)


def run_policy(env, agent, episodes: int, seed: int = 0,
               log: Any = print) -> dict[str, Any]:
    """Greedy episodes of ``agent`` on ``env``; success, steps, collisions, latency."""
    results = []
    for ep in range(episodes):
        obs, info = env.reset(seed=seed + ep)
        state, first, done = None, np.array([True]), False
        ret, steps, col = 0.0, 0, 0
        while not done:
            action, state = agent.policy({k: v[None] for k, v in obs.items()}, state, first,
                                         greedy=True)
            obs, r, term, trunc, info = env.step(action[0])
            first = np.array([False])
            ret, steps, col = ret + float(r), steps + 1, col + int(info.get("collided", 0))
            done = term or trunc
        results.append({"success": bool(info["is_success"]), "return": ret, "steps": steps,
                        "collisions": col, "lost": bool(info.get("lost", False))})
        log(f"episode {ep + 1}/{episodes}: {'reached' if info['is_success'] else 'missed'} "
            f"in {steps} steps, return {ret:.2f}, {col} collisions")
    lat = np.asarray(getattr(env.unwrapped, "latencies_ms", []) or [np.nan])
    return {"episodes": episodes,
            "success_rate": float(np.mean([r["success"] for r in results])),
            "mean_steps": float(np.mean([r["steps"] for r in results])),
            "mean_return": float(np.mean([r["return"] for r in results])),
            "mean_collisions": float(np.mean([r["collisions"] for r in results])),
            "lost_episodes": int(sum(r["lost"] for r in results)),
            "latency_ms_p50": float(np.nanpercentile(lat, 50)),
            "latency_ms_p95": float(np.nanpercentile(lat, 95)),
            "per_episode": results}


def check_policy_spaces(env, agent_obs_space, agent_act_space, where: str) -> None:
    """The bench env must offer the spaces the policy was trained on."""
    if env.action_space != agent_act_space:
        raise BenchError(f"{where}: the bench's action space {env.action_space} differs "
                         f"from the policy's {agent_act_space}: set env.action_type (and "
                         "amplitude/frequency levels) in the bench YAML as in training")
    for key, space in agent_obs_space.spaces.items():
        if key not in env.observation_space.spaces or \
                env.observation_space[key].shape != space.shape:
            raise BenchError(f"{where}: the policy sees '{key}' {space.shape}, the bench "
                             f"gives {env.observation_space.spaces.get(key)}: set env.obs_size")
