"""The microscope-frame renderer: geometry, ground truth, styles, independence of physics."""

import subprocess
import sys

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


@pytest.mark.parametrize("size", [(640, 480), (300, 200), (1280, 1024)])
def test_render_any_size_and_truth(size):
    lay = layouts.racetrack()
    ren = MicroscopeRenderer(lay, size)
    frame, truth = ren.render(lay.starts[0], 6.0)
    assert frame.shape == (size[1], size[0]) and frame.dtype == np.uint8
    assert np.allclose(truth.center, ren.mask_to_frame(lay.starts[0]))
    assert truth.visible and truth.radius == pytest.approx(6.0 * ren.scale)
    cx, cy = np.round(truth.center).astype(int)
    # The cluster is dark, the channel around it bright.
    assert frame[cy, cx] < 120
    assert np.median(frame[ren.free]) > 150


def test_coordinates_round_trip():
    ren = MicroscopeRenderer(layouts.maze(), (640, 480))
    xy = np.array([[3.0, 4.5], [100.2, 20.0]])
    assert np.allclose(ren.frame_to_mask(ren.mask_to_frame(xy)), xy)


def test_styles_and_options():
    lay = layouts.vascular()
    for style in (MicroscopeStyle(crosshair=True, noise_sigma=10, blur_sigma=2,
                                  illumination=0.4), FILLED):
        ren = MicroscopeRenderer(lay, (320, 240), style)
        frame, free = ren.chip_image()
        assert frame.shape == free.shape == (240, 320)
        assert 0.05 < free.mean() < 0.95
    with pytest.raises(ValueError, match="walls"):
        MicroscopeStyle(walls="dotted")


def test_occlusion_hides_robot():
    lay = layouts.racetrack()
    ren = MicroscopeRenderer(lay, (320, 240))
    c = ren.mask_to_frame(lay.starts[0])
    rect = (int(c[0]) - 20, int(c[1]) - 20, 40, 40)
    frame, truth = ren.render(lay.starts[0], 6.0, occluder=rect)
    assert not truth.visible
    assert frame[int(c[1]), int(c[0])] > 150


def test_video_jumps_and_occlusion():
    spec = VideoSpec(n_frames=30, frame_size=(320, 240), jump_frames=(10,),
                     occlusion=((20, 4),), seed=3)
    frames = list(synthetic_video(layouts.racetrack(), spec))
    assert len(frames) == 30
    jump = np.hypot(*(frames[10][1].center - frames[9][1].center))
    step = np.hypot(*(frames[5][1].center - frames[4][1].center))
    assert jump > 20 and step < 15
    assert not all(t.visible for _, t in frames[20:24])


def test_no_physics_import():
    code = ("import sys, microdreamer.microscope, microdreamer.vision; "
            "bad = [m for m in sys.modules if m.startswith('microdreamer.physics') "
            "or m.startswith('microdreamer.sim')]; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)
