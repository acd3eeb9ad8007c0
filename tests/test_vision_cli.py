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


# ---------------------------------------------------------------------- issue 14: bad input
def _write_folder(folder, frames):
    folder.mkdir()
    for i, f in enumerate(frames):
        cv2.imwrite(str(folder / f"f{i:04d}.png"), f)
    return folder


def _clean_error(capsys, *words):
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.startswith("error: "), err
    for w in words:
        assert w in err, err
    return err


@pytest.fixture()
def layout_npz(tmp_path):
    path = tmp_path / "layout.npz"
    layouts.racetrack().save(path)
    return path


def test_track_damaged_layout_is_a_clear_error(tmp_path, capsys, layout_npz):
    folder = _write_folder(tmp_path / "frames", [f for f, _ in _frames(3)])
    csv_path = tmp_path / "t.csv"
    raw = layout_npz.read_bytes()
    cases = {"truncated.npz": raw[: len(raw) // 2],
             "random.npz": np.random.default_rng(0).bytes(4000),
             "empty.npz": b""}
    for name, data in cases.items():
        bad = tmp_path / name
        bad.write_bytes(data)
        assert track_main([str(folder), "--csv", str(csv_path), "--layout", str(bad)]) == 2
        err = _clean_error(capsys, f"layout '{bad}'", "microdreamer segment")
        assert "BadZipFile" not in err and "allow_pickle" not in err and "pickle" not in err
    nomask = tmp_path / "nomask.npz"
    np.savez(nomask, other=np.zeros(3))
    assert track_main([str(folder), "--csv", str(csv_path), "--layout", str(nomask)]) == 2
    _clean_error(capsys, "holds no 'mask' array")
    objects = tmp_path / "objects.npz"
    np.savez(objects, mask=np.array([{"a": 1}], dtype=object))
    assert track_main([str(folder), "--csv", str(csv_path), "--layout", str(objects)]) == 2
    err = _clean_error(capsys, "never unpickled")
    assert "allow_pickle" not in err
    assert track_main([str(folder), "--csv", str(csv_path),
                       "--layout", str(tmp_path / "none.npz")]) == 2
    _clean_error(capsys, "does not exist")
    assert not csv_path.exists()


def test_track_keeps_an_existing_csv_until_the_video_is_checked(tmp_path, capsys):
    csv_path = tmp_path / "track.csv"
    csv_path.write_text("frame,x,y\n0,1,2\n")
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"not a video")
    for video in (tmp_path / "missing.mp4", junk, tmp_path):
        assert track_main([str(video), "--csv", str(csv_path)]) == 2
        capsys.readouterr()
        assert csv_path.read_text() == "frame,x,y\n0,1,2\n"
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temp


def test_track_exits_nonzero_when_the_robot_is_never_found(tmp_path, capsys):
    grey = np.full((240, 320), 128, np.uint8)
    folder = _write_folder(tmp_path / "frames", [grey] * 5)
    csv_path = tmp_path / "track.csv"
    csv_path.write_text("old\n")
    overlay = tmp_path / "o.avi"
    assert track_main([str(folder), "--csv", str(csv_path), "--overlay", str(overlay)]) == 1
    _clean_error(capsys, "not found in any of the 5 frames", "--area-threshold")
    assert csv_path.read_text() == "old\n" and not overlay.exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_segment_noise_image_has_no_channel_structure(tmp_path, capsys):
    noise = np.random.default_rng(0).integers(0, 65535, (240, 320), dtype=np.uint16)
    path = tmp_path / "noise16.png"
    cv2.imwrite(str(path), noise)
    out = tmp_path / "layout.npz"
    assert segment_main([str(path), "-o", str(out)]) == 2
    _clean_error(capsys, "no channel structure found")
    assert not out.exists()
    # A prompt does not make noise a chip either.
    assert segment_main([str(path), "-o", str(out), "--point", "100,100"]) == 2
    _clean_error(capsys, "no channel structure found")


def test_segment_two_chips_writes_the_candidates_preview_and_no_layout(tmp_path, capsys):
    """A full frame with two equal chips: the rule stops, the preview shows the numbered
    candidates, no layout is written; the suggested --point then works."""
    from microdreamer.microscope import full_frame

    two_chips = full_frame([layouts.racetrack(), layouts.racetrack()], below=False, seed=0)
    photo, out, prev = tmp_path / "frame.png", tmp_path / "layout.npz", tmp_path / "prev.png"
    cv2.imwrite(str(photo), two_chips.image)
    assert segment_main([str(photo), "-o", str(out), "--preview", str(prev)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err
    assert "#1" in err and "#2" in err and "--point" in err and str(prev) in err
    assert not out.exists()
    preview = cv2.imread(str(prev))
    assert preview.shape == (1080, 1920, 3)
    assert (np.abs(preview.astype(int) - cv2.imread(str(photo)).astype(int)).sum(axis=2)
            > 60).sum() > 1000  # the candidates are drawn
    # Without --preview: nothing is written, the error says how to see them.
    assert segment_main([str(photo), "-o", str(out)]) == 2
    assert "--preview" in capsys.readouterr().err and not out.exists()
    # Re-run as the error says, with candidate #1's point.
    point = err.split("#1 ")[1].split("--point ")[1].split(";")[0]
    assert segment_main([str(photo), "-o", str(out), "--point", point]) == 0
    assert out.exists()


def test_readme_segment_and_track_commands(tmp_path, monkeypatch, capsys):
    """The README's segment and track lines, as written, on a synthetic chip and video."""
    from pathlib import Path

    from microdreamer.cli import main

    monkeypatch.chdir(tmp_path)
    layout = layouts.racetrack()
    size = (640, 480)  # the README's --point 120,300 lies in this photo's channel
    image, truth = MicroscopeRenderer(layout, size).chip_image()
    assert truth[300, 120]
    cv2.imwrite("photo.png", image)
    spec = VideoSpec(n_frames=20, frame_size=size, seed=3)
    w = cv2.VideoWriter("video.mp4", cv2.VideoWriter_fourcc(*"mp4v"), 10, size)
    for f, _ in synthetic_video(layout, spec):
        w.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    w.release()
    readme = Path(__file__).resolve().parents[1] / "README.md"
    lines = [line.split("#")[0].split()[1:] for line in readme.read_text().splitlines()
             if line.startswith(("microdreamer segment", "microdreamer track"))]
    assert [a[0] for a in lines] == ["segment", "track"]
    for argv in lines:
        assert main(argv) == 0, (argv, capsys.readouterr().err)
    assert len(_read_csv("track.csv")) == 20
    for name in ("layout.npz", "preview.png", "mask.png", "overlay.mp4"):
        assert (tmp_path / name).is_file(), name
