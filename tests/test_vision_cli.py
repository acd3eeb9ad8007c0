"""The segment and track command-line functions."""

import csv
import subprocess
import sys

import cv2
import numpy as np
import pytest

from microdreamer import layouts
from microdreamer.microscope import MicroscopeRenderer, VideoSpec, synthetic_video
from microdreamer.vision.cli import segment_main, track_main


@pytest.fixture()
def photo(tmp_path):
    ren = MicroscopeRenderer(layouts.racetrack(), (300, 300))
    image, truth = ren.chip_image()
    path = tmp_path / "chip.png"
    cv2.imwrite(str(path), image)
    return path, truth


def test_segment_cli(photo, tmp_path):
    path, truth = photo
    out, prev, mask = tmp_path / "layout.npz", tmp_path / "prev.png", tmp_path / "mask.png"
    rc = segment_main([str(path), "-o", str(out), "--preview", str(prev), "--mask", str(mask),
                       "--point", "40,150", "--um-per-px", "2.5"])
    assert rc == 0
    with np.load(out) as data:
        assert data["mask"].dtype == bool and data["mask"].shape == (300, 300)
        assert float(data["um_per_px"]) == 2.5
    m = cv2.imread(str(mask), cv2.IMREAD_GRAYSCALE) > 127
    assert (m & truth).sum() / (m | truth).sum() > 0.95
    assert cv2.imread(str(prev)).shape == (300, 300, 3)
    layouts.from_mask(out)  # the layout loads back for training


def test_segment_cli_bad_input(tmp_path, capsys):
    assert segment_main([str(tmp_path / "missing.png")]) == 2
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"garbage")
    assert segment_main([str(junk)]) == 2
    black = tmp_path / "black.png"
    cv2.imwrite(str(black), np.zeros((64, 64), np.uint8))
    assert segment_main([str(black)]) == 2
    assert "error" in capsys.readouterr().err


def _frames(n=25):
    spec = VideoSpec(n_frames=n, frame_size=(320, 240), jump_frames=(12,), seed=5)
    return list(synthetic_video(layouts.racetrack(), spec))


def _read_csv(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_track_cli_folder_and_video(tmp_path):
    frames = _frames()
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, (f, _) in enumerate(frames):
        cv2.imwrite(str(folder / f"f{i:04d}.png"), f)
    (folder / "f9999.png").write_bytes(b"broken")  # an unreadable frame: lost, no crash
    out = tmp_path / "t.csv"
    assert track_main([str(folder), "--csv", str(out), "--overlay", str(tmp_path / "o.avi"),
                       "--target", "100,100"]) == 0
    rows = _read_csv(out)
    assert len(rows) == 26 and {"frame", "x", "y", "status"} <= set(rows[0])
    err = [np.hypot(float(r["x"]) - t.center[0], float(r["y"]) - t.center[1])
           for r, (_, t) in zip(rows, frames, strict=False) if r["x"]]
    assert len(err) >= 24 and np.median(err) < 1.5
    assert rows[-1]["status"] == "lost"
    assert (tmp_path / "o.avi").stat().st_size > 1000
    # Video files: write an AVI (MJPG) and track it.
    vid = tmp_path / "v.avi"
    w = cv2.VideoWriter(str(vid), cv2.VideoWriter_fourcc(*"MJPG"), 10, (320, 240))
    for f, _ in frames:
        w.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    w.release()
    out2 = tmp_path / "v.csv"
    assert track_main([str(vid), "--csv", str(out2)]) == 0
    assert len(_read_csv(out2)) == 25


def test_track_cli_bad_input(tmp_path):
    assert track_main([str(tmp_path / "nope.mp4"), "--csv", str(tmp_path / "a.csv")]) == 2
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"not a video")
    assert track_main([str(junk), "--csv", str(tmp_path / "b.csv")]) == 2
    empty = tmp_path / "empty"
    empty.mkdir()
    assert track_main([str(empty), "--csv", str(tmp_path / "c.csv")]) == 2


def test_module_entry_point(photo, tmp_path):
    path, _ = photo
    r = subprocess.run([sys.executable, "-m", "microdreamer.vision.cli", "segment", str(path),
                        "-o", str(tmp_path / "l.npz")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
