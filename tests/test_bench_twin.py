"""The bench path end to end on the digital twin: bytes, Algorithm 1, faults, SIGINT."""

import math
import os
import signal
import threading

import gymnasium as gym
import numpy as np
import pytest

import microdreamer  # noqa: F401  (registers microdreamer/Bench-v0)
from microdreamer.bench import session as session_mod
from microdreamer.bench.cli import CONFIGS
from microdreamer.bench.config import load_bench_config
from microdreamer.bench.env import BenchEnv
from microdreamer.bench.session import BenchError

TWIN = CONFIGS / "twin_maze.yaml"


def make(**overrides) -> BenchEnv:
    cfg = load_bench_config(TWIN, twin=True, overrides=overrides)
    return BenchEnv(cfg, twin=True)


def driven(env: BenchEnv) -> bool:
    """True when the twin's instruments put any drive on a PZT."""
    return bool((env.bench.world.drive()[:, 1] > 0).any())


def channel_on(env: BenchEnv) -> bool:
    return any(c["on"] for c in env.bench.world.channels.values())


@pytest.fixture
def env():
    e = make()
    yield e
    e.close()


def test_spaces_match_the_simulated_env(env):
    sim = gym.make("microdreamer/Maze-v0", layout_kwargs={"cells": 2}, max_steps=60)
    assert env.action_space == sim.action_space
    assert env.observation_space == sim.observation_space
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    # The processed view looks like the simulator's: the same walls and free space.
    sim_obs, _ = sim.reset(seed=0)
    walls_bench = (obs["image"] == 0).all(-1)
    walls_sim = (sim_obs["image"] == 0).all(-1)
    assert (walls_bench == walls_sim).mean() > 0.98


def test_exact_bytes_for_an_action(env):
    env.reset(seed=1)
    gen_log = env.bench.generators[0].resource.log
    serial = env.bench.driver.board._ser  # the TwinSerial behind the RelayBoard
    n_gen, n_ser = len(gen_log), len(serial.written)
    env.step(3)   # PZT 3 at the discrete action's 6 Vpp, 2.5 MHz
    sent = gen_log[n_gen:]
    wire = serial.written[n_ser:]
    assert b"P3\n" in wire
    assert sent[:1] == ["OUTPut1:STATe OFF"] or "OUTPut1:STATe ON" in sent
    assert "OUTPut1:STATe ON" in sent
    assert any(c.startswith("SOURce1:VOLTage:LEVel:IMMediate:AMPLitude 6") for c in sent)
    assert env.bench.world.active_pzt() == 3
    assert env.bench.world.drive()[2].tolist() == [2.5e6, 6.0]
    # The relay switched while the output was off: the output came on after P3.
    n_ser2, n_gen2 = len(serial.written), len(gen_log)
    env.step(5)
    sent = gen_log[n_gen2:]
    assert sent.index("OUTPut1:STATe OFF") < sent.index("OUTPut1:STATe ON")
    assert serial.written[n_ser2:][0] == b"P5\n"


def test_commands_are_clamped_to_the_limits(env):
    env.reset(seed=2)
    pzt, f, v = env.bench.driver.set(2, 5.0e6, 30.0)
    assert (pzt, f, v) == (2, 2.9e6, 14.0)
    assert env.bench.world.drive()[1].tolist() == [2.9e6, 14.0]
    env.bench.driver.off()
    assert not driven(env)


def test_episode_reaches_target_with_a_greedy_controller(env):
    """The planner-like homing controller on tracked positions gets there: rewards add up."""
    obs, _ = env.reset(seed=3)
    field = env.layout.distance_field(env.target, env.nominal_radius_px)
    done, info, total = False, {}, 0.0
    while not done:
        pzt = env._homing_pzt(env._xy, field)
        obs, r, term, trunc, info = env.step(pzt)
        total += r
        done = term or trunc
    assert info["is_success"], info
    assert total > 5.0     # alpha = 10 at the target
    assert not driven(env), "PZTs off at the end of the episode"


def test_camera_stop_switches_off_and_says_so(env):
    env.reset(seed=4)
    env.step(2)
    assert driven(env)
    env.bench.world.faults.camera_stopped = True
    with pytest.raises(BenchError, match="camera.*stopped delivering"):
        env.step(2)
    assert not driven(env) and not channel_on(env)


def test_generator_timeout_opens_the_relays(env):
    env.reset(seed=5)
    env.step(4)
    env.bench.world.faults.generator_timeout = True
    with pytest.raises(BenchError, match="outputs off"):
        env.step(6)
    # The generator does not answer, but the relay board opened every relay.
    assert env.bench.world.relay == 0 and not driven(env)
    env.bench.world.faults.generator_timeout = False


def test_scpi_error_is_reported_with_its_text(env):
    env.reset(seed=6)
    env.bench.world.faults.scpi_error = '-222,"Data out of range"'
    with pytest.raises(BenchError, match="Data out of range"):
        env.step(1)
    assert not driven(env) and not channel_on(env)


def test_serial_port_gone_turns_the_generator_off(env):
    env.reset(seed=7)
    env.step(1)
    env.bench.world.faults.serial_gone = True
    with pytest.raises(BenchError):
        env.step(2)
    assert not channel_on(env), "generator output off when the relay board is gone"


def test_lost_tracking_ends_the_episode_with_outputs_off():
    env = make(**{"safety.lost_frames": 6})
    try:
        env.reset(seed=8)
        env.step(2)
        env.bench.world.faults.robot_hidden = True
        done, steps, info = False, 0, {}
        while not done:
            _, _, term, trunc, info = env.step(2)
            done, steps = term or trunc, steps + 1
        assert info["lost"] and trunc and steps <= 3
        assert not driven(env)
        assert any("tracking lost" in t for t in env.bench.guard.trips)
    finally:
        env.close()


def test_watchdog_switches_off_when_commands_stop():
    env = make(**{"safety.watchdog_s": 0.2})
    try:
        env.reset(seed=9)
        env.step(3)
        assert driven(env)
        threading.Event().wait(0.6)
        assert not driven(env)
        assert any("watchdog" in t for t in env.bench.guard.trips)
    finally:
        env.close()


def test_second_env_shares_the_bench_and_preempts():
    a, b = make(), make()
    try:
        assert a.bench is b.bench
        a.reset(seed=10)
        b.reset(seed=11)           # an evaluation takes the bench
        _, r, term, trunc, info = a.step(2)
        assert trunc and not term and info["preempted"] and r == 0.0
        b.step(2)
    finally:
        a.close()
        bench = b.bench
        b.close()
    assert not session_mod._SESSIONS, "the last env closed the bench"
    assert bench.world.relay == 0


def test_vpp_rule_sets_amplitude_from_cluster_size():
    env = make(**{"env.vpp_rule": {"offset": -10.0, "vpp_min": 6.0, "vpp_max": 12.0}})
    try:
        env.reset(seed=12)
        area = env._obs.area
        _, _, _, _, info = env.step(1)
        expected = float(np.clip(math.sqrt(area) - 10.0, 6.0, 12.0))
        assert info["vpp"] == pytest.approx(expected, abs=0.01)
    finally:
        env.close()


def test_gymnasium_make_and_check_env():
    from gymnasium.utils.env_checker import check_env

    env = gym.make("microdreamer/Bench-v0", config=str(TWIN), twin=True)
    try:
        check_env(env.unwrapped, skip_render_check=True)
    finally:
        env.close()


@pytest.mark.skipif(threading.current_thread() is not threading.main_thread(),
                    reason="signal handlers need the main thread")
def test_sigint_mid_training_leaves_outputs_off_and_replay_intact(tmp_path):
    from microdreamer.replay import Replay
    from microdreamer.train import TrainConfig, train

    cfg = TrainConfig(env="microdreamer/Bench-v0",
                      env_kwargs={"config": str(TWIN), "twin": True,
                                  "video_dir": str(tmp_path / "run" / "videos")},
                      preset="size1m", num_envs=1, total_steps=100_000, prefill=10_000,
                      eval_every=100_000, run_dir=str(tmp_path / "run"))
    stop = threading.Event()

    def interrupt_mid_episode() -> None:
        # Ctrl-C once the collector's twin has run 200 frames (~50 steps), mid-episode.
        while not stop.wait(0.05):
            for entry in list(session_mod._SESSIONS.values()):
                if entry[0].world.frame > 200:
                    os.kill(os.getpid(), signal.SIGINT)
                    return

    watcher = threading.Thread(target=interrupt_mid_episode, daemon=True)
    watcher.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            train(cfg)
    finally:
        stop.set()
    benches = [entry[0] for entry in session_mod._SESSIONS.values()]
    assert benches, "the collector's bench is still open after the interrupt"
    for bench in benches:
        assert not (bench.world.drive()[:, 1] > 0).any()
        assert any("SIGINT" in t for t in bench.trips)
        bench.close()
    session_mod._SESSIONS.clear()
    replay = Replay(tmp_path / "run" / "replay", batch_length=8)
    assert len(replay) > 10
    assert list((tmp_path / "run" / "videos").glob("episode_*.mp4"))


def test_twin_time_is_real_or_accelerated():
    import time

    from microdreamer.bench.twin import TwinCamera, TwinWorld
    from microdreamer.layouts import maze

    world = TwinWorld(maze(cells=2), fps=50.0)
    fast = TwinCamera(world, px_per_mask_px=1.0, fps=50.0, realtime=False)
    t0 = time.monotonic()
    for _ in range(10):
        fast.read()
    accelerated = time.monotonic() - t0
    paced = TwinCamera(world, px_per_mask_px=1.0, fps=50.0, realtime=True)
    t0 = time.monotonic()
    for _ in range(11):
        paced.read()
    real = time.monotonic() - t0
    assert real >= 10 / 50.0 * 0.95          # ten frame periods after the first frame
    assert accelerated < real
    assert world.frame == 21                  # one physics frame per read


def test_planner_reset_drives_the_robot_back_to_a_start():
    env = make(**{"env.reset": "planner", "env.reset_steps": 120, "env.start_radius_um": 15.0})
    try:
        layout = env.layout
        r = env.nominal_radius_px
        ys, xs = np.nonzero(layout.clearance > 1.5 * r)
        pts = np.stack([xs, ys], 1).astype(float)
        d = np.min(np.hypot(*(pts[:, None] - layout.starts[None]).transpose(2, 0, 1)), axis=1)
        far = pts[np.argmax(d)]
        assert d.max() * layout.um_per_px > 2 * env.cfg.env.start_radius_um
        env.bench.world.place(far)
        env.reset(seed=13)
        _, dist_um = env._near_start(env._xy)
        assert dist_um <= env.cfg.env.start_radius_um + 5.0, dist_um
        assert not driven(env), "PZTs off after the reset routine"
    finally:
        env.close()
