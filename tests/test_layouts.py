import math
import warnings

import numpy as np
import pytest

from microdreamer import layouts as L
from microdreamer.layouts import Layout, LayoutError

ROBOT_PX = 7.5  # 15 um at 2 um/px


@pytest.mark.parametrize("name", sorted(L.GENERATORS))
def test_generators_are_valid_and_seeded(name):
    gen = L.GENERATORS[name]
    a, b = gen(seed=3), gen(seed=3)
    assert np.array_equal(a.mask, b.mask)
    np.testing.assert_array_equal(a.targets, b.targets)
    a.validate(ROBOT_PX)
    assert a.mask.any() and len(a.starts) and len(a.targets)


def test_generators_differ_with_seed():
    assert not np.array_equal(L.maze(seed=0).mask, L.maze(seed=1).mask)
    assert not np.array_equal(L.vascular(seed=0).mask, L.vascular(seed=1).mask)


def test_maze_is_perfect():
    # A perfect maze of n cells is a tree: n - 1 openings between cells.
    lay = L.maze(cells=5, corridor_um=20, wall_um=10, um_per_px=10)
    m = lay.mask
    cells = m[1::3, 1::3]
    assert cells.all()
    openings = int(m[1::3, 3:15:3].sum() + m[3:15:3, 1::3].sum())
    assert openings == 25 - 1


def test_maze_size_grows_with_cells():
    assert L.maze(cells=6).mask.shape[0] > L.maze(cells=3).mask.shape[0]


def test_vascular_narrows_by_murray():
    lay = L.vascular(depth=3, root_width_um=80, narrowing=0.794)
    widths = 2 * lay.half_width
    root = widths[int(lay.starts[0, 1]), int(lay.starts[0, 0])]
    leaf = np.mean([widths[int(y), int(x)] for x, y in lay.targets])
    assert leaf / root == pytest.approx(0.794 ** 3, rel=0.35)


def test_aneurysm_target_in_cavity():
    lay = L.aneurysm()
    tx, ty = lay.targets[0]
    # The cavity lies above the vessel: the target is higher than the start.
    assert ty < lay.starts[0, 1] - 20
    assert lay.clearance[int(ty), int(tx)] > ROBOT_PX


def test_geodesic_longer_than_euclidean_in_maze():
    lay = L.maze(cells=4)
    s, t = lay.starts[0], lay.targets[0]
    geo = float(lay.geodesic_distance(s, t, ROBOT_PX))
    assert math.isfinite(geo)
    assert geo > 1.2 * math.dist(s, t)


def test_geodesic_equals_straight_line_in_open_chamber():
    mask = np.ones((100, 100), bool)
    lay = Layout(mask, 1.0, starts=[[10, 50]], targets=[[90, 50]])
    d = float(lay.geodesic_distance(np.array([10.0, 50.0]), lay.targets[0], 5))
    assert d == pytest.approx(80.0, rel=0.03)


def test_continued_field_is_finite_and_keeps_the_reachable_values():
    # Two rooms joined by a gap a robot of radius 5 cannot pass: the far room and the walls
    # are inf for it; continued, each takes its nearest reachable pixel plus the way there.
    mask = np.zeros((60, 120), bool)
    mask[10:50, 5:55] = mask[10:50, 65:115] = True
    mask[28:32, 55:65] = True
    lay = Layout(mask, 1.0, starts=[[20, 30]], targets=[[40, 30]])
    raw = lay.distance_field(lay.targets[0], 5.0)
    cont = lay.distance_field(lay.targets[0], 5.0, continued=True)
    assert np.isinf(raw).any() and np.isfinite(cont).all()
    ok = np.isfinite(raw)
    assert np.allclose(cont[ok], raw[ok])
    # one pixel into the blocked gap costs about one pixel more than its reachable neighbour
    row = 30
    edge = int(np.flatnonzero(ok[row])[-1])
    assert 0.5 <= cont[row, edge + 1] - raw[row, edge] <= 1.5
    assert np.isinf(raw).sum() == np.isinf(lay.distance_field(lay.targets[0], 5.0)).sum()


def test_from_mask_png_roundtrip(tmp_path):
    import cv2

    img = np.zeros((60, 80), np.uint8)
    img[20:40, 5:75] = 255
    path = tmp_path / "chip.png"
    cv2.imwrite(str(path), img)
    lay = L.from_mask(path, um_per_px=1.0, robot_radius_um=5)
    assert lay.mask.sum() == 20 * 70
    assert (lay.clearance[lay.targets[:, 1].astype(int), lay.targets[:, 0].astype(int)] >= 5).all()
    lay.save(tmp_path / "lay.npz")
    again = L.from_mask(tmp_path / "lay.npz", robot_radius_um=5)
    assert np.array_equal(again.mask, lay.mask)
    np.testing.assert_allclose(again.targets, lay.targets)


def test_lab_maps_load(shared_data):
    for png in sorted((shared_data / "chips").glob("*.png")):
        if png.name == "default_mask_racetrack.png":
            continue  # a photo, not a mask: see the vision tests
        lay = L.from_mask(png)
        assert lay.mask.any() and max(lay.mask.shape) <= 256


def test_empty_mask_error(tmp_path):
    with pytest.raises(LayoutError, match="no free space"):
        L.from_mask(np.zeros((20, 20), np.uint8))


def test_too_narrow_error():
    mask = np.zeros((50, 50), bool)
    mask[24:27, :] = True
    with pytest.raises(LayoutError, match="wide enough"):
        L.from_mask(mask, um_per_px=1.0, robot_radius_um=10)


def test_unreachable_targets_error():
    mask = np.zeros((50, 100), bool)
    mask[10:40, 5:45] = True
    mask[10:40, 55:95] = True
    lay = Layout(mask, 1.0, starts=[[20, 25]], targets=[[75, 25]])
    with pytest.raises(LayoutError, match="reachable"):
        lay.validate(5)


def test_point_in_wall_error():
    lay = L.maze()
    lay.targets = np.array([[0.0, 0.0]], np.float32)
    with pytest.raises(LayoutError, match="in a wall"):
        lay.validate(ROBOT_PX)


def test_unreadable_file_error(tmp_path):
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not an image")
    with pytest.raises(LayoutError, match="cannot read"):
        L.from_mask(bad)
    with pytest.raises(LayoutError, match="does not exist"):
        L.from_mask(tmp_path / "missing.png")


def test_a_photo_given_as_mask_warns():
    """A mid-grey image (a microscope photo) still loads, but with a warning that names the
    fix; a black/white mask loads silently."""
    mask = np.zeros((60, 60), np.uint8)
    mask[10:50, 10:50] = 255
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        L.from_mask(mask, robot_radius_um=3)
    photo = np.clip(mask.astype(np.int16) * 0.6 + 60 + np.arange(60) % 7, 0, 255).astype(np.uint8)
    with pytest.warns(UserWarning, match="a photo, not a channel mask.*microdreamer segment"):
        L.from_mask(photo, robot_radius_um=3)
    assert L.mask_problem(np.stack([mask, mask, mask * 0], axis=2)).startswith("a colour")


def test_distinct_mazes_differ_and_say_when_there_are_too_few():
    from microdreamer.layouts import distinct_mazes, maze

    seeds = distinct_mazes((3, 2), 3)
    masks = {maze((3, 2), seed=s).mask.tobytes() for s in seeds}
    assert len(seeds) == len(masks) == 3
    more = distinct_mazes((3, 2), 1, avoid=seeds)
    assert maze((3, 2), seed=more[0]).mask.tobytes() not in masks
    with pytest.raises(ValueError, match="only 2 distinct"):
        distinct_mazes(2, 3, max_seed=200)
    assert distinct_mazes(2, 3, max_seed=200, strict=False) == distinct_mazes(2, 2)
