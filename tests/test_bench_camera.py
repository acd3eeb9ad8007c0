"""Bench camera sources: replay of videos and folders, live reader thread, dispatch, pacing."""

from __future__ import annotations

import importlib.util
import threading
import time

import cv2
import numpy as np
import pytest

from microdreamer import layouts
from microdreamer.bench.camera import (
    ROI,
    CameraError,
    EndOfStream,
    ImageFolderCamera,
    MMCoreCamera,
    OpenCVCamera,
    Pacer,
    VideoFileCamera,
    open_camera,
    to_uint8,
)
from microdreamer.microscope import VideoSpec, synthetic_video

N = 20
W, H = 160, 120
FPS = 25.0


@pytest.fixture(scope="module")
def frames() -> list[np.ndarray]:
    """Grey microscope-like frames with texture (so a wrong crop is visible)."""
    spec = VideoSpec(n_frames=N, frame_size=(W, H), speed_px=3.0, seed=3)
    return [f for f, _ in synthetic_video(layouts.racetrack(), spec)]


@pytest.fixture(scope="module")
def video(tmp_path_factory, frames) -> str:
    path = tmp_path_factory.mktemp("video") / "run.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (W, H), isColor=False)
    assert w.isOpened()
    for f in frames:
        w.write(f)
    w.release()
    return str(path)


def _bgr(f: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(f, cv2.COLOR_GRAY2BGR)


def _mad(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a.astype(np.float32) - b.astype(np.float32)).mean())


# ====================================================================== video file


def test_video_frames_match_timestamps_and_end(video, frames):
    with VideoFileCamera(video) as cam:
        assert cam.fps == pytest.approx(FPS)
        assert cam.frame_size == (W, H)
        for i, ref in enumerate(frames):
            img, t = cam.read()
            assert img.dtype == np.uint8 and img.shape == (H, W, 3)
            assert _mad(img, _bgr(ref)) < 3.0
            assert t == pytest.approx(i / FPS)
        assert cam.frames_read == N
        with pytest.raises(EndOfStream, match="end of file after 20 frames"):
            cam.read()
    assert issubclass(EndOfStream, CameraError)
    with pytest.raises(CameraError, match="after close"):
        cam.read()


def test_video_roi_crop_size_and_content(video, frames):
    x, y, w, h = 30, 20, 64, 48
    with VideoFileCamera(video, roi=(x, y, w, h)) as cam:
        assert cam.frame_size == (w, h) and cam.full_frame_size == (W, H)
        img, _ = cam.read()
    assert img.shape == (h, w, 3) and img.flags.c_contiguous
    ref = _bgr(frames[0])
    right = _mad(img, ref[y:y + h, x:x + w])
    assert right < 3.0
    assert right < 0.5 * _mad(img, ref[y + 6:y + 6 + h, x + 6:x + 6 + w])


def test_video_loop_wraps(video):
    with VideoFileCamera(video, loop=True) as cam:
        got = [cam.read() for _ in range(2 * N + 3)]
        assert cam.loops == 2
    assert np.array_equal(got[0][0], got[N][0]) and np.array_equal(got[2][0], got[2 * N + 2][0])
    ts = [t for _, t in got]
    assert np.all(np.diff(ts) > 0), "timestamps go on increasing across loops"
    assert ts[-1] == pytest.approx((2 * N + 2) / FPS)


def test_video_pacing_takes_real_time(video):
    n = 15
    with VideoFileCamera(video, fps=50.0, pace=True) as cam:
        t0 = time.monotonic()
        ts = [cam.read()[1] for _ in range(n)]
        paced = time.monotonic() - t0
    assert ts[-1] == pytest.approx((n - 1) / 50.0)   # media time follows the given fps
    assert 0.8 * (n - 1) / 50.0 < paced < 0.28 + 0.3
    with VideoFileCamera(video) as cam:
        t0 = time.monotonic()
        for _ in range(n):
            cam.read()
        fast = time.monotonic() - t0
    assert fast < 0.5 * paced


def test_missing_or_bad_video(tmp_path):
    with pytest.raises(CameraError, match="missing"):
        VideoFileCamera(tmp_path / "nope.avi")
    bad = tmp_path / "bad.avi"
    bad.write_bytes(b"not a video at all" * 10)
    with pytest.raises(CameraError, match="bad.avi"):
        VideoFileCamera(bad)


# ====================================================================== pacer


class _FakeClock:
    def __init__(self, oversleep: float = 0.0) -> None:
        self.t = 100.0
        self.oversleep = oversleep
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.sleeps.append(dt)
        self.t += dt + self.oversleep


def test_pacer_no_drift_and_resync_after_stall():
    clk = _FakeClock(oversleep=0.002)           # every sleep overshoots by 2 ms
    p = Pacer(10.0, clock=clk, sleep=clk.sleep)
    slots = [p.wait() for _ in range(50)]
    assert np.allclose(np.diff(slots), 0.1)     # the schedule, not the wake-ups
    assert clk.t == pytest.approx(100.0 + 49 * 0.1 + 0.002, abs=1e-9), "no accumulated drift"
    clk.t += 1.0                                # a 1 s stall
    s = p.wait()
    assert s == pytest.approx(clk.t) and p.resyncs == 1
    n_sleeps = len(clk.sleeps)
    p.wait()                                    # the next slot is one period later: no burst
    assert len(clk.sleeps) == n_sleeps + 1 and clk.sleeps[-1] == pytest.approx(0.1)
    with pytest.raises(ValueError):
        Pacer(0)


def test_pacer_real_clock():
    p = Pacer(100.0)
    t0 = time.monotonic()
    for _ in range(11):
        p.wait()
    assert 0.08 < time.monotonic() - t0 < 0.3


# ====================================================================== image folder


def test_folder_natural_order_grey_timestamps_and_end(tmp_path):
    for i in (1, 2, 10, 3, 11):                 # names f1 f2 f3 f10 f11
        cv2.imwrite(str(tmp_path / f"f{i}.png"), np.full((30, 40), i * 10, np.uint8))
    (tmp_path / "notes.txt").write_text("ignored")
    with ImageFolderCamera(tmp_path, fps=10.0) as cam:
        got = [cam.read() for _ in range(5)]
        with pytest.raises(EndOfStream):
            cam.read()
    assert [int(f[0, 0]) for f, _ in got] == [10, 20, 30, 100, 110]
    assert all(f.shape == (30, 40) for f, _ in got), "grey stays grey"
    assert [t for _, t in got] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4])
    with ImageFolderCamera(tmp_path, loop=True) as cam:
        vals = [int(cam.read()[0][0, 0]) for _ in range(7)]
    assert vals == [10, 20, 30, 100, 110, 10, 20]


def test_folder_16bit_tiff_scaling(tmp_path):
    img = np.zeros((20, 30), np.uint16)
    img[:, 10:20] = 2048
    img[:, 20:] = 3000                          # a 12-bit camera, not saturated
    img[0, 0] = 1000
    assert cv2.imwrite(str(tmp_path / "a.tif"), img)
    assert cv2.imread(str(tmp_path / "a.tif"), cv2.IMREAD_UNCHANGED).dtype == np.uint16
    with ImageFolderCamera(tmp_path, bit_depth=12) as cam:     # fixed: v * 255 / 4095
        fixed, _ = cam.read()
    assert fixed.dtype == np.uint8 and fixed.shape == (20, 30)
    assert fixed[5, 25] == round(3000 * 255 / 4095) and fixed[5, 15] == 128
    assert fixed[5, 5] == 0 and fixed[0, 0] == round(1000 * 255 / 4095)
    with ImageFolderCamera(tmp_path) as cam:        # per-frame min-max stretch
        stretched, _ = cam.read()
    assert stretched[5, 5] == 0 and stretched[5, 25] == 255
    assert stretched[5, 15] == round(2048 * 255 / 3000)
    assert to_uint8(np.full((4, 4), 7, np.uint16)).max() == 0
    assert np.array_equal(to_uint8(img, 16), np.round(img / 257.0).astype(np.uint8))


def test_folder_colour_stays_bgr(tmp_path):
    img = np.zeros((10, 12, 3), np.uint8)
    img[..., 0] = 200                           # blue
    cv2.imwrite(str(tmp_path / "c.png"), img)
    with ImageFolderCamera(tmp_path) as cam:
        out, _ = cam.read()
    assert out.shape == (10, 12, 3) and out[0, 0, 0] == 200 and out[0, 0, 2] == 0


def test_folder_empty_missing_and_roi_outside(tmp_path):
    with pytest.raises(CameraError, match="no image files"):
        ImageFolderCamera(tmp_path)
    with pytest.raises(CameraError, match="missing"):
        ImageFolderCamera(tmp_path / "absent")
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((120, 160), np.uint8))
    with pytest.raises(CameraError) as e:
        ImageFolderCamera(tmp_path, roi=(100, 10, 80, 50))
    msg = str(e.value)
    assert "x=100, y=10, w=80, h=50" in msg and "160x120" in msg
    with pytest.raises(CameraError, match="w, h > 0"):
        ROI.parse((0, 0, 0, 5))
    assert ROI.parse({"x": 1, "y": 2, "w": 3, "h": 4}).as_tuple() == (1, 2, 3, 4)


def test_folder_size_change_and_unreadable(tmp_path):
    cv2.imwrite(str(tmp_path / "a1.png"), np.zeros((20, 20), np.uint8))
    cv2.imwrite(str(tmp_path / "a2.png"), np.zeros((20, 30), np.uint8))
    (tmp_path / "a3.png").write_bytes(b"garbage")
    with ImageFolderCamera(tmp_path) as cam:
        cam.read()
        with pytest.raises(CameraError, match="changed from 20x20 to 30x20"):
            cam.read()
        with pytest.raises(CameraError, match="a3.png"):
            cam.read()


# ====================================================================== OpenCV live


def test_opencv_nonexistent_device_fails_fast():
    t0 = time.monotonic()
    with pytest.raises(CameraError) as e:
        OpenCVCamera(57, timeout_s=2.0)
    assert time.monotonic() - t0 < 1.5
    msg = str(e.value)
    assert "camera 57" in msg and "camera.source" in msg and "other program" in msg


def test_opencv_on_video_file(video, frames):
    with OpenCVCamera(video) as cam:
        assert cam.is_file and cam.fps == pytest.approx(FPS)
        got = []
        t_prev = -1.0
        while True:
            try:
                img, t = cam.read()
            except EndOfStream:
                break
            assert t >= t_prev and abs(t - time.monotonic()) < 5
            t_prev = t
            got.append(img)
    assert len(got) == N
    assert all(_mad(a, _bgr(b)) < 3.0 for a, b in zip(got, frames, strict=True))


class FakeCapture:
    """Numbered 8x8 frames (number in pixels [0, 0] and [0, 1]) every ``period_s``.

    After ``n_frames`` it returns (False, None) at once, or blocks until ``unblock`` is set
    (a camera whose driver hangs).
    """

    def __init__(self, n_frames: int | None = None, period_s: float = 0.0,
                 block: bool = False) -> None:
        self.n_frames, self.period_s, self.block = n_frames, period_s, block
        self.count = 0
        self.unblock = threading.Event()
        self.released = False
        self.props: dict[int, float] = {}

    def isOpened(self) -> bool:  # noqa: N802 - OpenCV's name
        return True

    def read(self):
        if self.n_frames is not None and self.count >= self.n_frames:
            if self.block:
                self.unblock.wait(10.0)
            return False, None
        if self.period_s:
            time.sleep(self.period_s)
        self.count += 1
        f = np.zeros((8, 8), np.uint8)
        f[0, 0], f[0, 1] = self.count % 256, self.count // 256
        return True, f

    def set(self, prop: int, value: float) -> bool:
        self.props[prop] = value
        return True

    def get(self, prop: int) -> float:
        return self.props.get(prop, 0.0)

    def release(self) -> None:
        self.released = True


def _number(f: np.ndarray) -> int:
    return int(f[0, 0]) + 256 * int(f[0, 1])


@pytest.mark.parametrize("block", [False, True], ids=["returns-false", "blocks"])
def test_live_reader_times_out_with_frame_count(block):
    fake = FakeCapture(n_frames=3, period_s=0.002, block=block)
    cam = OpenCVCamera(0, timeout_s=0.3, capture_factory=lambda s, api: fake)
    try:
        img, t = cam.read()
        assert img.shape == (8, 8) and 1 <= _number(img) <= 3
        assert abs(t - time.monotonic()) < 1.0
        time.sleep(0.05)                        # let all 3 arrive
        if _number(img) < 3:
            assert _number(cam.read()[0]) == 3  # the newest, never an older one
        t0 = time.monotonic()
        with pytest.raises(CameraError) as e:
            cam.read()
        waited = time.monotonic() - t0
        assert 0.25 < waited < 1.0
        assert "camera 0: no frame for 0.3 s (delivered 3 frames)" in str(e.value)
        assert "cable" in str(e.value)
    finally:
        fake.unblock.set()
        cam.close()
    assert fake.released


def test_live_reader_drops_stale_frames():
    fake = FakeCapture(period_s=0.001)
    with OpenCVCamera("0", timeout_s=1.0, fps=33, capture_factory=lambda s, api: fake) as cam:
        assert fake.props[cv2.CAP_PROP_FPS] == 33 and cam.fps == 33
        time.sleep(0.15)                        # a slow consumer: ~100 frames arrive
        first_after_wait = _number(cam.read()[0])   # the frame kept from opening
        newest = _number(cam.read()[0])
        delivered = cam.frames_delivered
        assert delivered > 30
        assert newest >= delivered - 3, "read() returns the newest frame, not a queued one"
        seen = [newest] + [_number(cam.read()[0]) for _ in range(5)]
        assert all(b > a for a, b in zip(seen, seen[1:], strict=False)), "never a repeat"
        assert cam.frames_dropped > 20
        assert first_after_wait < newest


def test_live_opening_without_frames_times_out():
    fake = FakeCapture(n_frames=0)
    t0 = time.monotonic()
    with pytest.raises(CameraError, match="no frame within 0.2 s"):
        OpenCVCamera(2, timeout_s=0.2, capture_factory=lambda s, api: fake)
    assert time.monotonic() - t0 < 1.5
    assert fake.released


def test_live_roi_validated_and_applied():
    fake = FakeCapture(period_s=0.001)
    with pytest.raises(CameraError, match="outside the 8x8 frame"):
        OpenCVCamera(0, roi=(4, 4, 8, 2), capture_factory=lambda s, api: fake)
    with OpenCVCamera(0, roi=(0, 0, 4, 2), capture_factory=lambda s, api: FakeCapture()) as cam:
        img, _ = cam.read()
        assert img.shape == (2, 4) and img.flags.c_contiguous and cam.frame_size == (4, 2)


# ====================================================================== dispatch


class FakeCore:
    """The part of CMMCorePlus that MMCoreCamera uses: 12-bit images, numbered."""

    def __init__(self, stall_after: int | None = None) -> None:
        self.count = 0
        self.buffer: list[np.ndarray] = []
        self.running = False
        self.loaded: str | None = None
        self.exposure = 10.0
        self.stall_after = stall_after

    def loadSystemConfiguration(self, f):  # noqa: N802
        self.loaded = str(f)

    def getCameraDevice(self):  # noqa: N802
        return "Camera"

    def setCameraDevice(self, label):  # noqa: N802
        pass

    def setExposure(self, ms):  # noqa: N802
        self.exposure = ms

    def getExposure(self):  # noqa: N802
        return self.exposure

    def getImageBitDepth(self):  # noqa: N802
        return 12

    def startContinuousSequenceAcquisition(self, interval_ms=0):  # noqa: N802
        self.running = True

    def stopSequenceAcquisition(self):  # noqa: N802
        self.running = False

    def getRemainingImageCount(self):  # noqa: N802
        if self.running and not self.buffer and (self.stall_after is None
                                                 or self.count < self.stall_after):
            for _ in range(3):                   # three new images arrived while waiting
                self.count += 1
                self.buffer.append(np.full((6, 5), self.count * 100, np.uint16))
        return len(self.buffer)

    def popNextImage(self):  # noqa: N802
        return self.buffer.pop(0)


def test_open_camera_dispatch(tmp_path, video):
    folder = tmp_path / "imgs"
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), np.zeros((12, 16), np.uint8))
    with open_camera(str(folder)) as cam:
        assert isinstance(cam, ImageFolderCamera) and cam.frame_size == (16, 12)
    with open_camera(video, roi=(0, 0, 32, 16), fps=50, loop=True) as cam:
        assert isinstance(cam, VideoFileCamera) and cam.fps == 50 and cam.loop
        assert cam.frame_size == (32, 16)
    for src in (0, "1"):
        with open_camera(src, capture_factory=lambda s, api: FakeCapture()) as cam:
            assert isinstance(cam, OpenCVCamera) and isinstance(cam.source, int)
    url = "rtsp://192.0.2.1/stream"
    seen = []
    with open_camera(url, capture_factory=lambda s, api: seen.append(s) or FakeCapture()) as cam:
        assert isinstance(cam, OpenCVCamera) and seen == [url]
    with open_camera(video, kind="opencv") as cam:
        assert isinstance(cam, OpenCVCamera) and cam.is_file
    cfg = tmp_path / "scope.cfg"
    cfg.write_text("# Micro-Manager config\n")
    core = FakeCore()
    with open_camera(str(cfg), core=core, exposure_ms=20.0) as cam:
        assert isinstance(cam, MMCoreCamera) and core.loaded == str(cfg)
        assert core.exposure == 20.0
    with pytest.raises(CameraError, match="57"):
        open_camera(57)


def test_open_camera_errors(tmp_path, video):
    with pytest.raises(CameraError) as e:
        open_camera(str(tmp_path / "nothing_here.mp4"))
    msg = str(e.value)
    assert "nothing_here.mp4" in msg
    assert all(k in msg for k in ("opencv", "video", "folder", "mmcore"))
    with pytest.raises(CameraError, match="kind 'webcam' unknown"):
        open_camera(0, kind="webcam")
    with pytest.raises(CameraError, match="use kind 'folder'"):
        open_camera(str(tmp_path), kind="video")
    with pytest.raises(CameraError, match="not a folder"):
        open_camera(video, kind="folder")
    with pytest.raises(CameraError):
        open_camera(None)


# ====================================================================== Micro-Manager


def test_mmcore_missing_package_error(tmp_path):
    if importlib.util.find_spec("pymmcore_plus") is not None:
        pytest.skip("pymmcore_plus is installed: the missing-package error cannot occur")
    with pytest.raises(CameraError, match=r"pip install 'microdreamer\[mmcore\]'"):
        MMCoreCamera()
    with pytest.raises(CameraError, match=r"microdreamer\[mmcore\]"):
        open_camera("demo", kind="mmcore")
    with pytest.raises(CameraError, match="does not exist"):
        MMCoreCamera(tmp_path / "absent.cfg")


def test_mmcore_logic_with_a_fake_core():
    """Newest image, 12-bit scaling, stale images drained, timeout (no pymmcore_plus needed)."""
    core = FakeCore(stall_after=12)
    with MMCoreCamera(core=core, roi=(1, 1, 3, 4), timeout_s=0.2) as cam:
        img, t = cam.read()
        assert img.dtype == np.uint8 and img.shape == (4, 3)
        assert img[0, 0] == round(300 * 255 / 4095)     # newest of the first three
        img, _ = cam.read()
        assert img[0, 0] == round(600 * 255 / 4095) and cam.frames_dropped == 4
        cam.read(), cam.read()
        with pytest.raises(CameraError, match=r"no frame for 0.2 s \(delivered 12 frames\)"):
            cam.read()
        assert cam.fps == pytest.approx(100.0)
    assert not core.running


def test_mmcore_demo_camera():
    pytest.importorskip("pymmcore_plus", reason="pymmcore-plus not installed "
                                                "(optional extra microdreamer[mmcore])")
    from pymmcore_plus import find_micromanager

    if not find_micromanager():
        pytest.skip("Micro-Manager device adapters not found (`mmcore install` needs the "
                    "network; set MICROMANAGER_PATH)")
    with MMCoreCamera(exposure_ms=5.0, roi=(0, 0, 64, 32)) as cam:
        img, _ = cam.read()
        assert img.dtype == np.uint8 and img.shape[:2] == (32, 64)
