"""Chip segmentation: synthetic chips of every layout type, the real racetrack photo,
point prompts, bad input and the optional SAM backend."""

import importlib.util
from pathlib import Path

import cv2
import numpy as np
import pytest

from microdreamer import layouts
from microdreamer.microscope import FILLED, MicroscopeRenderer, MicroscopeStyle
from microdreamer.vision import SegmentationError, iou, segment_classical, segment_sam
from microdreamer.vision import segment_chip as segment

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
PHOTO = DATA / "chips" / "default_mask_racetrack.png"
TRUTH = DATA / "chips" / "default_mask_racetrack_segmented.png"

LAYOUTS = {
    "maze": lambda: layouts.maze(),
    "vascular": lambda: layouts.vascular(),
    "racetrack": lambda: layouts.racetrack(),
    "aneurysm": lambda: layouts.aneurysm(),
    "straight": lambda: layouts.channel("straight"),
    "curved": lambda: layouts.channel("curved"),
}
NOISY = MicroscopeStyle(crosshair=True, noise_sigma=6, blur_sigma=1.2, illumination=0.3)


@pytest.mark.parametrize("name", sorted(LAYOUTS))
@pytest.mark.parametrize("style", [MicroscopeStyle(), NOISY, FILLED],
                         ids=["outline", "noisy", "filled"])
def test_synthetic_iou(name, style):
    ren = MicroscopeRenderer(LAYOUTS[name](), (480, 360), style, seed=1)
    image, truth = ren.chip_image()
    seg = segment_classical(image)
    assert iou(seg.mask, truth) >= 0.95


def test_outline_gap_does_not_leak():
    # Regression: a 6x6 maze, noisy outline style at 400x400 (the benchmark's former
    # worst case, IoU 0.66): a 2-px gap in a faint outline joined the channel to the
    # walls and the outside.
    style = MicroscopeStyle(noise_sigma=10, blur_sigma=1.5, illumination=0.4,
                            crosshair=True, n_debris=100)
    ren = MicroscopeRenderer(layouts.maze(cells=6, seed=2), (400, 400), style, seed=2)
    image, truth = ren.chip_image(2)
    assert iou(segment_classical(image).mask, truth) >= 0.95


def test_bridge_gaps_along_lines_only():
    from microdreamer.vision.segment import bridge_gaps, line_orientation

    img = np.full((60, 80), 200, np.uint8)
    cv2.line(img, (5, 20), (74, 20), 90, 2)  # an outline with a 4-px gap ...
    img[18:23, 38:42] = 200
    cv2.line(img, (5, 26), (74, 26), 90, 2)  # ... and a parallel one 6 px away
    lines = img < 150
    angle, coherence = line_orientation(cv2.GaussianBlur(img.astype(np.float32), (0, 0), 1))
    out = bridge_gaps(lines, angle, coherence, length=9)
    assert out[20, 38:42].all()  # the gap is closed
    assert not out[23:25, 10:70].any()  # the strip between the lines stays free


def test_ports_cut_at_image_edge():
    mask = np.zeros((200, 200), bool)
    mask[40:160, 40:160] = True  # chip body
    mask[90:110, 0:40] = True  # a narrow inlet running off the left edge
    image = np.where(mask, 200, 90).astype(np.uint8)
    seg = segment_classical(image)
    assert not seg.mask[:, :30].any()
    assert seg.mask[50:150, 50:150].all()
    kept = segment_classical(image, points=[[10, 100]])
    assert kept.mask[95:105, 5:30].all()


def test_point_prompt_picks_region():
    lay = layouts.racetrack()
    ren = MicroscopeRenderer(lay, (400, 400))
    image, truth = ren.chip_image()
    centre = ren.mask_to_frame(np.array(lay.mask.shape[::-1]) / 2.0)
    inner = segment_classical(image, points=[centre])
    # The island inside the ring (it shares only the split outline with the ring).
    assert (inner.mask & truth).sum() < 0.03 * inner.mask.sum() and inner.mask.sum() > 1000
    ring = segment_classical(image, points=[ren.mask_to_frame(lay.starts[0])])
    assert iou(ring.mask, truth) >= 0.95
    both = segment_classical(image, points=[centre, ren.mask_to_frame(lay.starts[0])])
    assert both.mask.sum() > ring.mask.sum()


def test_to_layout_and_colour_input():
    ren = MicroscopeRenderer(layouts.maze(), (320, 320))
    image, _ = ren.chip_image()
    seg = segment(cv2.cvtColor(image, cv2.COLOR_GRAY2BGR))
    lay = seg.to_layout(um_per_px=2.5)
    assert lay.mask.shape == (320, 320) and lay.um_per_px == 2.5
    assert lay.mask[lay.starts[:, 1].astype(int), lay.starts[:, 0].astype(int)].all()


@pytest.mark.skipif(not PHOTO.exists(), reason="../shared/data (the lab's racetrack photo) "
                                               "is absent in this checkout")
def test_real_racetrack_photo():
    image = cv2.imread(str(PHOTO))
    truth = cv2.imread(str(TRUTH), cv2.IMREAD_GRAYSCALE) > 127
    assert iou(segment_classical(image).mask, truth) >= 0.90
    # A prompt in the ring gives the same region as the no-prompt rule.
    assert iou(segment_classical(image, points=[[100, 300]]).mask, truth) >= 0.90


@pytest.mark.parametrize("bad", [np.zeros((100, 100), np.uint8), np.full((50, 60), 200, np.uint8),
                                 np.zeros((0, 0)), np.zeros((4, 4), np.uint8), None])
def test_bad_images(bad):
    with pytest.raises(SegmentationError):
        segment_classical(bad)


def test_bad_point_and_backend():
    image, _ = MicroscopeRenderer(layouts.maze(), (200, 200)).chip_image()
    with pytest.raises(SegmentationError, match="outside"):
        segment_classical(image, points=[[500, 5]])
    with pytest.raises(SegmentationError, match="backend"):
        segment(image, backend="magic")
    with pytest.raises(SegmentationError, match="checkpoint"):
        segment(image, backend="sam")


HAS_SAM = importlib.util.find_spec("segment_anything") is not None


@pytest.mark.skipif(HAS_SAM, reason="segment-anything is installed: the missing-package "
                                    "error cannot be exercised")
def test_sam_missing_package_error(tmp_path):
    image, _ = MicroscopeRenderer(layouts.maze(), (200, 200)).chip_image()
    with pytest.raises(SegmentationError, match=r"microdreamer\[sam\]"):
        segment_sam(image, tmp_path / "sam_vit_b.pth")


@pytest.mark.skipif(not HAS_SAM, reason="segment-anything (optional extra 'sam') is not "
                                        "installed; it pulls a multi-GB torchvision")
def test_sam_missing_and_wrong_checkpoint(tmp_path):
    image, _ = MicroscopeRenderer(layouts.maze(), (200, 200)).chip_image()
    with pytest.raises(SegmentationError, match="does not exist"):
        segment_sam(image, tmp_path / "absent_vit_b.pth")
    bad = tmp_path / "sam_vit_b_bad.pth"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(SegmentationError, match="cannot load"):
        segment_sam(image, bad)
