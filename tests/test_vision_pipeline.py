"""Pipeline.process: the observation the env gives, from microscope frames."""

import numpy as np
import pytest

from microdreamer import layouts
from microdreamer.microscope import MicroscopeRenderer, VideoSpec, synthetic_video
from microdreamer.render import ProcessedView
from microdreamer.vision import Calibration, Pipeline, Status


def make(layout, size=(480, 360), **kw):
    ren = MicroscopeRenderer(layout, size)
    cal = Calibration(um_per_px=layout.um_per_px / ren.scale, crop=ren.calibration_crop())
    return ren, Pipeline(layout, cal, target_xy=layout.targets[0], **kw)


def test_observation_matches_processed_view():
    lay = layouts.racetrack()
    ren, pipe = make(lay, robot_radius_px=6.0, target_radius_px=5.0)
    frame, truth = ren.render(lay.starts[0], 6.0, color=True)
    obs = pipe.process(frame)
    assert obs.status in (Status.TRACKING, Status.REACQUIRED)
    assert np.hypot(*(obs.robot_mask_xy - lay.starts[0])) < 1.0
    assert np.hypot(*(obs.robot_frame_xy - truth.center)) < 1.5
    env = obs.as_env_obs()
    assert env["image"].shape == (64, 64, 3) and env["image"].dtype == np.uint8
    assert env["agent_xy"].dtype == np.float32 and env["agent_xy"].shape == (2,)
    h, w = lay.mask.shape
    assert np.allclose(env["agent_xy"], obs.robot_mask_xy / [w, h], atol=1e-6)
    assert np.allclose(env["target_xy"], lay.targets[0] / [w, h], atol=1e-6)
    expected = ProcessedView(lay.mask).render(obs.robot_mask_xy, 6.0, lay.targets[0], 5.0)
    assert np.array_equal(env["image"], expected)
    assert obs.cleaned is not None and obs.cleaned.shape[:2] == pipe._wall_chip.shape
    assert set(obs.timing_ms) >= {"track", "view", "total"} and obs.area > 50


def test_rotation_and_crop_calibration():
    lay = layouts.maze()
    pipe = Pipeline(lay, Calibration(crop=(10, 20, 300, 300), rotation_deg=90.0),
                    frame_size=(400, 400))
    m = pipe.frame_to_mask(np.array([159.5, 169.5]))  # crop centre -> mask centre
    assert np.allclose(m, np.array(lay.mask.shape[::-1]) / 2 - 0.5, atol=1e-6)
    back = pipe.mask_to_frame(pipe.frame_to_mask(np.array([[50.0, 60.0]])))
    assert np.allclose(back, [[50.0, 60.0]])


def test_lost_robot_and_bad_frames():
    lay = layouts.racetrack()
    ren, pipe = make(lay)
    frame, _ = ren.render(lay.starts[0], 6.0)
    first = pipe.process(frame)
    empty, _ = ren.render(None, 0.0)
    obs = pipe.process(empty)
    assert obs.status == Status.LOST and obs.robot_mask_xy is None
    # The view draws no robot; agent_xy keeps the last known position.
    assert not (obs.image[..., 2] > 200)[obs.image[..., 0] < 50].any()
    assert np.allclose(obs.agent_xy, first.agent_xy)
    for bad in (None, np.zeros((0, 0)), np.zeros((10, 10), np.uint8),
                np.zeros(ren.size[::-1], np.uint8)):
        obs = pipe.process(bad)
        assert obs.status == Status.LOST and obs.image.shape == (64, 64, 3)
    assert pipe.process(frame).robot_mask_xy is not None


def test_video_through_pipeline():
    lay = layouts.vascular()
    spec = VideoSpec(n_frames=40, frame_size=(480, 360), jump_frames=(20,), seed=4)
    ren, pipe = make(lay, size=spec.frame_size)
    errs = []
    for frame, truth in synthetic_video(lay, spec):
        obs = pipe.process(frame)
        if obs.robot_mask_xy is not None:
            errs.append(np.hypot(*(obs.robot_mask_xy - truth.mask_xy)))
    # Within a mask px: the integer crop rounds the letterbox offset by up to 0.5 px.
    assert len(errs) >= 38 and np.median(errs) < 1.0


def test_bad_calibration():
    with pytest.raises(ValueError, match="um_per_px"):
        Calibration(um_per_px=0.0)
    with pytest.raises(ValueError, match="crop"):
        Calibration(crop=(0, 0, 0, 10))
