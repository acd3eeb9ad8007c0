import math

import numpy as np
import pytest

from microdreamer import layouts as L
from microdreamer.layouts import Layout
from microdreamer.physics import (
    BENCH_DIRECTIONS,
    FlowField,
    PhysicsConfig,
    Randomization,
    SwarmPhysics,
    brenner_normal,
    faxen_parallel,
    minnaert_frequency_hz,
    resonance_response,
)


def open_chamber(size=400):
    mask = np.ones((size, size), bool)
    return Layout(mask, 1.0, starts=[[size / 2, size / 2]], targets=[[10, 10]])


def drive_for(pzt, n=8, vpp=10.0, freq=2.5e6):
    d = np.zeros((n, 2))
    d[:, 0] = freq
    if pzt is not None:
        d[pzt, 1] = vpp
    return d


def test_minnaert_frequency():
    # Air in water: 3.28 / R0[m] Hz, so 1 um -> 3.28 MHz.
    assert minnaert_frequency_hz(1.0) == pytest.approx(3.28e6)
    assert minnaert_frequency_hz(2.0) == pytest.approx(1.64e6)


def test_resonance_peaks_near_minnaert():
    cfg = PhysicsConfig(bubble_radius_um=1.3, bubble_radius_spread=0.01, freq_ref_hz=2.5e6)
    f = np.linspace(1.0e6, 5.0e6, 401)
    r = resonance_response(f, cfg)
    f_peak = f[np.argmax(r)]
    # Peak of the damped response sits at f0 / sqrt(1 - delta^2/2)-ish, close to f0.
    assert f_peak == pytest.approx(3.28e6 / 1.3, rel=0.05)
    assert resonance_response(cfg.freq_ref_hz, cfg) == pytest.approx(1.0)


def test_wall_mobility_factors():
    assert faxen_parallel(1e9) == pytest.approx(1.0, abs=1e-6)
    assert faxen_parallel(0.0) == pytest.approx(1 - 9 / 16 + 1 / 8 - 45 / 256 - 1 / 16)
    assert brenner_normal(1e9) == pytest.approx(1.0, abs=1e-3)
    assert brenner_normal(0.0) == pytest.approx(0.05)
    assert faxen_parallel(0.1) < faxen_parallel(1.0) < faxen_parallel(10.0)


@pytest.mark.parametrize("pzt", range(8))
def test_each_pzt_pushes_along_its_direction(pzt):
    """A PZT pushes the swarm away from its side (along the wave), on average."""
    lay = open_chamber(800)
    cfg = PhysicsConfig(latency_frames=0, bias_um_s=(0.0, 0.0), noise_um=0.1, noise_dof=30,
                        burst_shape=0,
                        gain_um_s=tuple(map(tuple, BENCH_DIRECTIONS * 100.0)))
    phys = SwarmPhysics(lay, cfg)
    s = phys.reset(400, 400, np.random.default_rng(pzt))
    for _ in range(99):
        phys.step(s, drive_for(pzt))
    disp = np.array([s.x - 400, s.y - 400])
    direction = BENCH_DIRECTIONS[pzt]
    assert 250 < disp @ direction < 350  # 3 s at 100 um/s
    assert abs(disp @ np.array([-direction[1], direction[0]])) < 30


def test_default_gains_follow_bench_directions():
    cfg = PhysicsConfig()
    gain = np.asarray(cfg.gain_um_s)
    for i, direction in enumerate(BENCH_DIRECTIONS):
        cos = gain[i] @ direction / np.linalg.norm(gain[i])
        assert cos > 0.6, f"PZT {i + 1} gain {gain[i]} points away from {direction}"


def test_force_grows_with_amplitude_squared():
    phys = SwarmPhysics(open_chamber(), PhysicsConfig(bias_um_s=(0.0, 0.0)))
    v1 = np.hypot(*phys.drive_velocity_px(drive_for(1, vpp=5.0), 15.0))
    v2 = np.hypot(*phys.drive_velocity_px(drive_for(1, vpp=10.0), 15.0))
    assert v2 / v1 == pytest.approx(4.0)


def test_frequency_changes_force():
    phys = SwarmPhysics(open_chamber(), PhysicsConfig())
    on = np.hypot(*phys.drive_velocity_px(drive_for(1, freq=2.5e6), 15.0))
    off = np.hypot(*phys.drive_velocity_px(drive_for(1, freq=1.0e6), 15.0))
    assert off < 0.5 * on


def test_latency_delays_response():
    lay = open_chamber()
    cfg = PhysicsConfig(latency_frames=3, noise_um=1e-6, bias_um_s=(0.0, 0.0))
    phys = SwarmPhysics(lay, cfg)
    s = phys.reset(200, 200, np.random.default_rng(0))
    xs = []
    for _ in range(5):
        phys.step(s, drive_for(1))
        xs.append(s.x)
    assert abs(xs[2] - 200) < 1e-3 and xs[4] > xs[3] > 200


def test_never_enters_wall_random_walk():
    lay = L.maze()
    phys = SwarmPhysics(lay, PhysicsConfig(noise_um=3.0))
    rng = np.random.default_rng(0)
    s = phys.reset(*lay.starts[0], rng)
    min_gap = np.inf
    for i in range(100_000):
        phys.step(s, drive_for(int(rng.integers(8)), vpp=14.0))
        r_px = s.radius_um / lay.um_per_px
        min_gap = min(min_gap, float(lay.clearance_at(np.array([s.x, s.y]))) - r_px)
        assert lay.mask[int(round(s.y)), int(round(s.x))]
        if s.radius_um < 8:
            s = phys.reset(*lay.starts[i % len(lay.starts)], rng)
    assert min_gap > -0.5


def test_collision_shrinks_radius_and_slides():
    mask = np.zeros((100, 200), bool)
    mask[20:80, :] = True
    lay = Layout(mask, 1.0, starts=[[100, 50]], targets=[[150, 50]])
    cfg = PhysicsConfig(latency_frames=0, noise_um=1e-6, bias_um_s=(0.0, 0.0),
                        gain_um_s=tuple(map(tuple, BENCH_DIRECTIONS * 300.0)))
    phys = SwarmPhysics(lay, cfg)
    s = phys.reset(100, 50, np.random.default_rng(0))
    collided = 0
    for _ in range(60):  # push down-right into the bottom wall
        phys.step(s, drive_for(4))
        collided += s.collided
    assert collided > 0 and s.radius_um < cfg.radius_um
    assert s.on_wall
    assert s.x > 150  # it slid along the wall


def test_same_seed_same_trajectory():
    lay = L.maze()

    def run(seed):
        phys = SwarmPhysics(lay, PhysicsConfig())
        s = phys.reset(*lay.starts[0], np.random.default_rng(seed))
        for i in range(300):
            phys.step(s, drive_for(i % 8))
        return s.x, s.y, s.radius_um

    assert run(1) == run(1)
    assert run(1) != run(2)


def test_flow_poiseuille_profile_in_straight_channel():
    lay = L.channel("straight", width_um=80, length_um=400, um_per_px=2.0)
    flow = FlowField(lay)
    col = lay.mask.shape[1] // 2
    free = np.flatnonzero(lay.mask[:, col])
    u = flow.vx[free, col]
    # Zero at the wall, maximum (1.5x the mean) at the centre, parabolic between.
    assert u[0] < 0.2 * u.max() and u[-1] < 0.2 * u.max()
    centre = free[len(free) // 2]
    assert flow.vx[centre, col] == pytest.approx(u.max(), rel=0.02)
    assert u.max() == pytest.approx(1.5, rel=0.1)
    assert u.mean() == pytest.approx(1.0, rel=0.1)
    assert np.all(flow.vx[lay.mask] >= -1e-6)  # inlet left -> outlet right


def test_flow_follows_curved_channel():
    lay = L.channel("curved")
    flow = FlowField(lay)
    h, w = lay.mask.shape
    rows = np.arange(h)[:, None]
    centre = (rows * lay.mask).sum(0) / lay.mask.sum(0)  # centre line y(x)
    slope = np.gradient(centre)
    xs = np.arange(10, w - 10)
    ys = np.round(centre[xs]).astype(int)
    v = np.stack([flow.vx[ys, xs], flow.vy[ys, xs]], 1)
    tangent = np.stack([np.ones_like(xs, float), slope[xs]], 1)
    cos = (v * tangent).sum(1) / (np.linalg.norm(v, axis=1) * np.linalg.norm(tangent, axis=1))
    assert np.median(cos) > 0.97 and cos.min() > 0.8


def test_pulsatile_flow_varies_with_period():
    lay = L.channel("straight")
    cfg = PhysicsConfig(flow_speed_um_s=100.0, flow_pulse_amplitude=0.8, flow_pulse_hz=1.0,
                        latency_frames=0, noise_um=1e-6)
    phys = SwarmPhysics(lay, cfg, FlowField(lay))
    s = phys.reset(20, lay.mask.shape[0] / 2, np.random.default_rng(0))
    steps = []
    for _ in range(66):  # two periods at 33 fps
        x0 = s.x
        phys.step(s, drive_for(None))
        steps.append(s.x - x0)
    steps = np.array(steps)
    assert steps.max() > 3 * steps.min() > 0
    # Same phase one period apart: same speed.
    assert steps[8] == pytest.approx(steps[8 + 33], rel=0.1)
    assert np.argmax(steps[:33]) == pytest.approx(8, abs=2)  # peak at a quarter period


def test_randomization_changes_parameters():
    cfg = PhysicsConfig()
    rnd = Randomization.default().sample(cfg, np.random.default_rng(0))
    assert rnd.gain_um_s != cfg.gain_um_s and rnd.noise_um != cfg.noise_um
    assert Randomization().sample(cfg, np.random.default_rng(0)) is cfg


def test_bad_config_errors():
    with pytest.raises(ValueError, match="latency_frames"):
        PhysicsConfig(latency_frames=-1)
    with pytest.raises(ValueError, match="unknown physics"):
        PhysicsConfig().with_updates(warp_drive=1)
    with pytest.raises(ValueError, match="radius_min_um"):
        PhysicsConfig(radius_um=5, radius_min_um=6)


def test_four_pzt_layout():
    cfg = PhysicsConfig(n_pzt=4)
    assert np.asarray(cfg.gain_um_s).shape == (4, 2)
    lab = PhysicsConfig.lab_sim(n_pzt=4)
    assert np.asarray(lab.gain_um_s).shape == (4, 2)
    assert math.isclose(np.linalg.norm(lab.gain_um_s[0]), 200.0)
