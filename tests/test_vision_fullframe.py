"""Issue 14: segmenting a full 1920x1080 camera frame (vignetted round field of view,
inlet/outlet ports, a dark-bordered rectangle below the chip) without a point prompt,
and stopping with a list of candidates when several regions could be the channel."""

import numpy as np
import pytest

from microdreamer import layouts
from microdreamer.microscope import full_frame
from microdreamer.vision import iou, segment_classical
from microdreamer.vision.segment import AmbiguousChannelError

LAYOUT = layouts.racetrack()


@pytest.fixture(scope="module")
def frame():
    return full_frame(LAYOUT, seed=0)


@pytest.fixture(scope="module")
def two_chips():
    return full_frame([LAYOUT, LAYOUT], below=False, seed=0)


def test_full_frame_is_deterministic_and_realistic(frame):
    again = full_frame(LAYOUT, seed=0)
    assert frame.image.shape == (1080, 1920) and np.array_equal(frame.image, again.image)
    assert not np.array_equal(frame.image, full_frame(LAYOUT, seed=1).image)
    cx, cy, r = frame.fov
    img = frame.image.astype(float)
    assert img[:60, :60].mean() < 25  # dark outside the field of view
    ys, xs = np.nonzero(frame.truth)
    centre = img[int(cy) - 20:int(cy) + 20, int(cx) - 20:int(cx) + 20].mean()
    rim = img[int(cy) - 10:int(cy) + 10, int(cx - 0.9 * r):int(cx - 0.85 * r)].mean()
    assert rim < 0.8 * centre  # vignetting
    assert (frame.free & ~frame.truth).sum() > 0.1 * frame.truth.sum()  # the ports
    # The case of the issue: the rectangle below the chip is enclosed and larger than the
    # channel, so "the largest enclosed region" picked it.
    x, y, w, h = frame.below
    assert w * h > frame.truth.sum() and y > ys.max()


@pytest.mark.parametrize("fov_radius", [None, 0.56 * 1080], ids=["round", "clipped"])
def test_full_frame_without_point_gives_the_channel(frame, fov_radius):
    ff = frame if fov_radius is None else full_frame(LAYOUT, seed=0, fov_radius=fov_radius)
    seg = segment_classical(ff.image)
    # Measured 0.991 (round) / 0.992 (clipped by the frame): the ports are cut off at
    # the rim as they are at the image edge of a cropped photo.
    assert iou(seg.mask, ff.truth) >= 0.97


def test_full_frame_with_a_point_gives_the_channel(frame):
    seg = segment_classical(frame.image, points=[frame.mask_to_frame(LAYOUT.starts[0])])
    assert iou(seg.mask, frame.truth) >= 0.97  # measured 0.991


def test_two_equal_chips_stop_with_the_candidates(two_chips):
    with pytest.raises(AmbiguousChannelError) as info:
        segment_classical(two_chips.image)
    err = info.value
    assert len(err.candidates) == 2
    boxes = sorted(two_chips.chips, key=lambda b: b[1])
    for cand, (x, y, w, h) in zip(sorted(err.candidates, key=lambda c: c.centroid[1]), boxes,
                                  strict=True):
        cx, cy = cand.centroid
        assert x <= cx < x + w and y <= cy < y + h  # one candidate per chip
        px, py = cand.point
        assert two_chips.truth[py, px]  # the suggested --point lies in that channel
        assert f"--point {px},{py}" in str(err)
        assert cand.ports == 2 and cand.thinness > 40
    assert "could be the channel" in str(err) and "--point X,Y" in str(err)
    # The suggested point selects that chip's channel.
    top = min(err.candidates, key=lambda c: c.centroid[1])
    seg = segment_classical(two_chips.image, points=[top.point])
    x, y, w, h = boxes[0]
    chip = np.zeros_like(two_chips.truth)
    chip[y:y + h, x:x + w] = two_chips.truth[y:y + h, x:x + w]
    assert iou(seg.mask, chip) >= 0.97
