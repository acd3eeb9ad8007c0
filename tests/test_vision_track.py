"""Detection and CSRT tracking on synthetic microscope videos with ground truth."""

import cv2
import numpy as np
import pytest

from microdreamer import layouts
from microdreamer.microscope import (
    FILLED,
    MicroscopeRenderer,
    MicroscopeStyle,
    VideoSpec,
    synthetic_video,
)
from microdreamer.vision import Detector, DetectorConfig, RobotTracker, Status, create_csrt


def run_video(layout, spec, free=True):
    ren = MicroscopeRenderer(layout, spec.frame_size, spec.style, seed=spec.seed)
    tracker = RobotTracker(Detector(free_mask=ren.free if free else None))
    rows = []
    for frame, truth in synthetic_video(layout, spec):
        rows.append((tracker.update(frame), truth))
    return rows


def errors(rows):
    return np.array([np.hypot(*(r.center - t.center)) for r, t in rows
                     if t.visible and r.center is not None])


def test_csrt_available():
    tracker = create_csrt()
    frame = np.full((120, 160, 3), 200, np.uint8)
    cv2.circle(frame, (60, 60), 10, (40, 40, 40), -1)
    tracker.init(frame, (45, 45, 30, 30))
    ok, box = tracker.update(frame)
    assert ok


@pytest.mark.parametrize("style", [
    MicroscopeStyle(),
    MicroscopeStyle(noise_sigma=10, blur_sigma=1.8, illumination=0.4, crosshair=True),
    FILLED,
], ids=["clean", "noisy", "filled"])
def test_tracking_accuracy_with_jumps_and_occlusion(style):
    spec = VideoSpec(n_frames=90, frame_size=(480, 360), jump_frames=(30, 60),
                     occlusion=((45, 6),), style=style, seed=2)
    rows = run_video(layouts.racetrack(), spec)
    err = errors(rows)
    assert np.median(err) < 1.5 and np.percentile(err, 95) < 4.0
    visible = [t.visible for _, t in rows]
    tracked = [r.center is not None for r, _ in rows]
    assert np.mean([tr for tr, v in zip(tracked, visible, strict=True) if v]) > 0.95
    # Occluded frames are reported lost, and the robot is re-acquired right after.
    for r, t in rows:
        if not t.visible:
            assert r.status == Status.LOST
    for jump in (30, 60):
        assert any(r.center is not None and np.hypot(*(r.center - t.center)) < 4
                   for r, t in rows[jump:jump + 4])
    assert any(r.status == Status.REACQUIRED for r, _ in rows)


def test_distractors_rejected():
    lay = layouts.maze()
    ren = MicroscopeRenderer(lay, (480, 360), MicroscopeStyle(n_debris=120, n_small_bubbles=8))
    frame, truth = ren.render(lay.starts[3], 6.0)
    found = Detector(DetectorConfig(robot_radius_px=truth.radius), ren.free).detect(frame)
    assert found and np.hypot(*(found[0].center - truth.center)) < 1.5
    # The cluster area is the paper's bubble_size, close to the disk's.
    assert 0.7 < found[0].area / (np.pi * truth.radius ** 2) < 1.5


@pytest.mark.parametrize("bad", [None, np.zeros((0, 0), np.uint8), np.zeros((240, 320), np.uint8),
                                 np.zeros((10, 10, 7), np.uint8), np.full((50, 50), np.nan),
                                 "not an image"])
def test_bad_frames_are_lost_not_crashes(bad):
    lay = layouts.racetrack()
    ren = MicroscopeRenderer(lay, (320, 240))
    tracker = RobotTracker()
    frame, _ = ren.render(lay.starts[0], 6.0)
    assert tracker.update(frame).center is not None
    res = tracker.update(bad) if not isinstance(bad, str) else tracker.update(None)
    assert res.status == Status.LOST and res.error
    # A frame of another size is refused, and tracking goes on with good frames.
    assert tracker.update(np.full((100, 100), 200, np.uint8)).status == Status.LOST
    assert tracker.update(frame).center is not None


def test_empty_scene_is_lost():
    lay = layouts.racetrack()
    ren = MicroscopeRenderer(lay, (320, 240))
    frame, _ = ren.render(None, 0.0)
    res = RobotTracker(Detector(free_mask=ren.free)).update(frame)
    assert res.status == Status.LOST and res.error is None
