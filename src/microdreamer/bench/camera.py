"""Bench camera sources: a live camera, a recorded video, a folder of images, Micro-Manager.

Every source is a :class:`Camera`: ``read()`` returns ``(frame, timestamp)`` with the
region of interest already cropped, so the vision pipeline and the policy see the same
square crop (e.g. 831x831 px) whether the frames come from the microscope camera at
~33 fps or from a recording of it.

Frames:
    ``numpy.uint8``, grey ``(H, W)`` or BGR ``(H, W, 3)``, as the source delivers them
    (no needless colour conversion; OpenCV's video decoders and most UVC/V4L2 cameras
    deliver BGR even for a monochrome sensor). Deeper images (16-bit TIFFs, 12-bit
    scientific cameras through Micro-Manager) are reduced to ``uint8`` by
    :func:`to_uint8`. A returned frame is C-contiguous (OpenCV trackers and
    ``cv2`` functions need that) and owned by the caller: no source reuses or writes it
    later. A crop that keeps whole rows is a view of a freshly decoded frame; any other
    crop is copied.

Timestamps (seconds, float):
    * live sources (:class:`OpenCVCamera` on a device or a stream, :class:`MMCoreCamera`):
      ``time.monotonic()`` when the frame arrived (read by the background reader, or
      found in Micro-Manager's buffer), so they compare directly with the monotonic
      clock of the rest of the bench (drive commands, safety watchdog).
    * :class:`OpenCVCamera` on a video file: ``time.monotonic()`` when it was decoded.
    * offline replay (:class:`VideoFileCamera`, :class:`ImageFolderCamera`): the media
      time ``n / fps``, ``n`` counting the frames delivered since opening (0, 1, 2 ...;
      it keeps increasing across loops, so time never goes backwards), whether or not
      the replay is paced.

Live cameras: ``cv2.VideoCapture.read`` blocks, and frames a slow consumer does not
fetch would pile up in the driver's queue, so the policy would act on the past.
:class:`OpenCVCamera` therefore grabs in a background thread that keeps only the newest
frame; ``read()`` waits for a frame newer than the one it returned last and raises
:class:`CameraError` when none comes within ``timeout_s``. Frames overwritten before
being read are counted in ``frames_dropped``.

:func:`open_camera` picks the source from what ``camera.source`` of the bench YAML says.
"""

from __future__ import annotations

import logging
import math
import os
import re
import sys
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

log = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp")
STREAM_PREFIXES = ("rtsp://", "rtsps://", "rtmp://", "http://", "https://", "udp://", "tcp://")
KINDS = ("auto", "opencv", "video", "folder", "mmcore")
DEFAULT_FOLDER_FPS = 33.0
"""Rate assumed for a folder of images (the bench camera's) when no ``fps`` is given."""
DEFAULT_VIDEO_FPS = 33.0
"""Rate assumed for a video whose container states none, when no ``fps`` is given."""
MMCORE_INSTALL = "pip install 'microdreamer[mmcore]'"


class CameraError(RuntimeError):
    """The camera cannot deliver frames: not opened, stalled, bad ROI, missing file ..."""


class EndOfStream(CameraError):
    """A video or folder replayed without ``loop`` has no more frames."""


# ====================================================================== helpers


def to_uint8(image: np.ndarray, bit_depth: int | None = None) -> np.ndarray:
    """``image`` as ``uint8``, keeping its channels.

    The rule, for images deeper than 8 bits (uint16, int32, float ...):

    * ``bit_depth`` given (e.g. 12 for a 12-bit camera, 16 for full-range 16-bit): a fixed
      scaling ``value * 255 / (2**bit_depth - 1)``, clipped. The same for every frame, so
      brightness thresholds of the tracker stay meaningful: prefer it on the bench.
    * ``bit_depth`` None: per-frame min-max stretch to 0..255 (a constant frame gives 0).
      Shows any dynamic range, but the contrast changes from frame to frame.

    ``uint8`` images are returned unchanged; ``bool`` images become 0 / 255.
    """
    if image.dtype == np.uint8:
        return image
    if image.dtype == np.bool_:
        return image.astype(np.uint8) * 255
    if bit_depth is not None:
        if not 1 <= int(bit_depth) <= 32:
            raise ValueError(f"bit_depth must be 1..32, got {bit_depth}")
        scale = 255.0 / (2.0 ** int(bit_depth) - 1.0)
        out = image.astype(np.float32) * scale
        return np.clip(out + 0.5, 0, 255).astype(np.uint8)
    img = image.astype(np.float32)
    finite = np.isfinite(img)
    if not finite.all():
        img = np.where(finite, img, 0.0).astype(np.float32)
    lo, hi = float(img.min()), float(img.max())
    if hi <= lo:
        return np.zeros(image.shape, np.uint8)
    return np.clip((img - lo) * (255.0 / (hi - lo)) + 0.5, 0, 255).astype(np.uint8)


def _natural_key(path: Path) -> list[Any]:
    """Sort key treating digit runs as numbers: frame_2 before frame_10."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


def _describe(source: object) -> str:
    if isinstance(source, int):
        return f"camera {source}"
    return f"camera '{source}'"


@dataclass(frozen=True)
class ROI:
    """Region of interest ``(x, y, w, h)`` in full-frame pixels, applied by cropping.

    ``x, y`` is the top-left corner (column, row); the crop is
    ``frame[y:y + h, x:x + w]``.
    """

    x: int
    y: int
    w: int
    h: int

    def __post_init__(self) -> None:
        for name in ("x", "y", "w", "h"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise CameraError(f"roi.{name} must be an integer (pixels), got {v!r}")
            object.__setattr__(self, name, int(v))
        if self.x < 0 or self.y < 0 or self.w <= 0 or self.h <= 0:
            raise CameraError(f"roi {self.as_tuple()} needs x, y >= 0 and w, h > 0 "
                              f"(roi is (x, y, w, h) in frame px)")

    @classmethod
    def parse(cls, value: ROI | Sequence[int] | dict | None) -> ROI | None:
        """An ROI from ``(x, y, w, h)``, ``{"x":, "y":, "w":, "h":}``, an ROI or None."""
        if value is None or isinstance(value, ROI):
            return value
        if isinstance(value, dict):
            try:
                vals = [value[k] for k in ("x", "y", "w", "h")]
            except KeyError as e:
                raise CameraError(f"roi {value} lacks key {e}: give x, y, w, h (frame px)"
                                  ) from None
        else:
            try:
                vals = list(value)
            except TypeError:
                raise CameraError(f"roi must be (x, y, w, h) in frame px, got {value!r}"
                                  ) from None
        if len(vals) != 4:
            raise CameraError(f"roi must be (x, y, w, h) in frame px, got {value!r}")
        out = []
        for v in vals:
            if isinstance(v, float) and v.is_integer():
                v = int(v)
            out.append(v)
        return cls(*out)

    def as_tuple(self) -> tuple[int, int, int, int]:
        """``(x, y, w, h)``."""
        return (self.x, self.y, self.w, self.h)

    def validate(self, frame_w: int, frame_h: int, source: str = "camera") -> None:
        """Raise :class:`CameraError` unless the ROI lies inside a ``frame_w x frame_h`` frame."""
        if self.x + self.w > frame_w or self.y + self.h > frame_h:
            raise CameraError(
                f"{source}: roi (x={self.x}, y={self.y}, w={self.w}, h={self.h}) lies "
                f"outside the {frame_w}x{frame_h} frame (needs x + w <= {frame_w} and "
                f"y + h <= {frame_h}): fix camera.roi in the bench YAML")

    def apply(self, frame: np.ndarray) -> np.ndarray:
        """The crop, C-contiguous (a view when it keeps whole rows, else a copy)."""
        return np.ascontiguousarray(frame[self.y:self.y + self.h, self.x:self.x + self.w])


# ====================================================================== pacing


class Pacer:
    """Hands out frame slots at a fixed rate on the monotonic clock.

    ``wait()`` sleeps until the next slot. Slots are ``t0 + k / fps``, computed from the
    schedule (not from when the caller woke up), so oversleeping does not accumulate
    drift. After a stall longer than ``max_lag_s`` (default: one frame period) the
    schedule restarts from now instead of bursting through the missed slots, since a
    replay (or a twin) that catches up would feed the policy frames faster than the
    camera ever could. The first call returns at once.
    """

    def __init__(self, fps: float, max_lag_s: float | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        fps = float(fps)
        if not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"Pacer fps must be > 0, got {fps}")
        self.fps = fps
        self.period = 1.0 / fps
        self.max_lag_s = self.period if max_lag_s is None else float(max_lag_s)
        self._clock = clock
        self._sleep = sleep
        self._next: float | None = None
        self.resyncs = 0
        """How many times a stall made the schedule restart."""

    def reset(self) -> None:
        """Restart the schedule: the next ``wait()`` returns at once."""
        self._next = None

    def wait(self) -> float:
        """Sleep until the next frame slot; return the slot's time (monotonic seconds)."""
        now = self._clock()
        if self._next is None:
            self._next = now
        elif now < self._next:
            self._sleep(self._next - now)
        elif now - self._next > self.max_lag_s:
            self._next = now
            self.resyncs += 1
        slot = self._next
        self._next = slot + self.period
        return slot


# ====================================================================== interface


class Camera(ABC):
    """A frame source. Use as a context manager so the device is always released.

    Not thread-safe: call ``read()`` from one thread.
    """

    def __init__(self, roi: ROI | Sequence[int] | dict | None = None) -> None:
        self.roi = ROI.parse(roi)
        self._frames_read = 0
        self._full_size: tuple[int, int] | None = None
        self._closed = False

    # ------------------------------------------------------------------ interface
    @abstractmethod
    def read(self) -> tuple[np.ndarray, float]:
        """The next frame (ROI applied) and its timestamp in seconds (see the module doc).

        Raises :class:`CameraError` when no frame can be delivered, :class:`EndOfStream`
        at the end of a replay without loop.
        """

    @abstractmethod
    def close(self) -> None:
        """Release the device or file; idempotent."""

    @property
    def frame_size(self) -> tuple[int, int]:
        """``(w, h)`` of the frames ``read()`` returns (after the ROI)."""
        if self.roi is not None:
            return (self.roi.w, self.roi.h)
        if self._full_size is None:
            raise CameraError(f"{self.name}: frame size unknown before the first frame")
        return self._full_size

    @property
    def full_frame_size(self) -> tuple[int, int] | None:
        """``(w, h)`` of the frames before the ROI, once known."""
        return self._full_size

    @property
    @abstractmethod
    def fps(self) -> float | None:
        """Frame rate the source reports or replays at; None when unknown."""

    @property
    def frames_read(self) -> int:
        """Frames returned by ``read()`` so far."""
        return self._frames_read

    @property
    def name(self) -> str:
        """How messages name this source."""
        return type(self).__name__

    @property
    def closed(self) -> bool:
        """Whether ``close()`` was called."""
        return self._closed

    # ------------------------------------------------------------------ helpers
    def _first_frame(self, frame: np.ndarray) -> None:
        """Record the full frame size and check the ROI against it."""
        h, w = frame.shape[:2]
        self._full_size = (int(w), int(h))
        if self.roi is not None:
            self.roi.validate(w, h, self.name)

    def _finish(self, frame: np.ndarray) -> np.ndarray:
        """Check the size is unchanged, crop, count."""
        h, w = frame.shape[:2]
        if self._full_size is None:
            self._first_frame(frame)
        elif (w, h) != self._full_size:
            raise CameraError(f"{self.name}: frame size changed from "
                              f"{self._full_size[0]}x{self._full_size[1]} to {w}x{h}")
        out = self.roi.apply(frame) if self.roi is not None else np.ascontiguousarray(frame)
        self._frames_read += 1
        return out

    def _check_open(self) -> None:
        if self._closed:
            raise CameraError(f"{self.name}: read() after close()")

    def __enter__(self) -> Camera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __iter__(self) -> Iterator[tuple[np.ndarray, float]]:
        """``(frame, timestamp)`` until the end of a replay (never ends for a live camera)."""
        while True:
            try:
                yield self.read()
            except EndOfStream:
                return

    def __del__(self) -> None:
        try:
            if not self._closed:
                self.close()
        except Exception:  # noqa: BLE001 - never raise from a finaliser
            pass


def _native(frame: np.ndarray, bit_depth: int | None = None) -> np.ndarray:
    """A decoded image as uint8 grey or BGR: deep images scaled, alpha dropped."""
    if frame.ndim == 3 and frame.shape[2] == 1:
        frame = frame[:, :, 0]
    frame = to_uint8(frame, bit_depth)
    if frame.ndim == 3 and frame.shape[2] == 4:
        frame = cv2.cvtColor(frame, cv2.COLOR_BGRA2BGR)
    return frame


# ====================================================================== OpenCV


class CaptureLike(Protocol):
    """What :class:`OpenCVCamera` needs of a ``cv2.VideoCapture`` (tests inject fakes)."""

    def isOpened(self) -> bool: ...  # noqa: N802 - OpenCV's name
    def read(self) -> tuple[bool, np.ndarray | None]: ...
    def set(self, prop: int, value: float) -> bool: ...
    def get(self, prop: int) -> float: ...
    def release(self) -> None: ...


def _default_capture(source: int | str, api_preference: int, timeout_s: float) -> CaptureLike:
    """``cv2.VideoCapture``; streams get OpenCV's open / read timeouts so they cannot hang."""
    if isinstance(source, str) and source.lower().startswith(STREAM_PREFIXES):
        ms = int(max(1.0, timeout_s) * 1000)
        params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, ms, cv2.CAP_PROP_READ_TIMEOUT_MSEC, ms]
        try:
            return cv2.VideoCapture(source, api_preference, params)
        except (cv2.error, TypeError):
            pass
    return cv2.VideoCapture(source, api_preference)


def _device_hint(index: int) -> str:
    """What to check when device ``index`` does not open, from what the OS shows."""
    hints = []
    if sys.platform.startswith("linux"):
        dev = Path(f"/dev/video{index}")
        present = sorted(str(p) for p in Path("/dev").glob("video*"))
        if not dev.exists():
            hints.append(f"there is no {dev} (video devices present: "
                         f"{', '.join(present) if present else 'none'}); check the device "
                         f"index and that the camera is plugged in")
        elif not os.access(dev, os.R_OK | os.W_OK):
            hints.append(f"permission denied on {dev}: add the user to group 'video' "
                         f"(sudo usermod -aG video $USER, then log in again)")
    if not hints:
        hints.append("check the device index, the permission to open it, and that the "
                     "camera is plugged in")
    hints.append("close any other program holding the camera (the vendor viewer, "
                 "Micro-Manager, another microdreamer)")
    hints.append("set camera.source in the bench YAML")
    return "; ".join(hints)


class OpenCVCamera(Camera):
    """A camera, stream or video file through ``cv2.VideoCapture``.

    Args:
        source: device index (0, 1 ...; a digit string is taken as one), a video file
            path, or a stream URL (rtsp://, http:// ...).
        roi: ``(x, y, w, h)`` crop in full-frame px, checked against the first frame.
        fps: requested frame rate (``CAP_PROP_FPS``; best effort, drivers may ignore it).
        frame_size: requested ``(w, h)`` before the ROI (``CAP_PROP_FRAME_WIDTH/HEIGHT``;
            best effort). The ``frame_size`` property gives what is actually delivered.
        timeout_s: longest wait for a frame (live sources) before :class:`CameraError`.
        api_preference: OpenCV backend (``cv2.CAP_ANY``, ``cv2.CAP_V4L2``, ``cv2.CAP_DSHOW``,
            ``cv2.CAP_MSMF``, ``cv2.CAP_FFMPEG`` ...).
        capture_factory: ``f(source, api_preference) -> capture`` replacing
            ``cv2.VideoCapture`` (tests, or vendor SDK wrappers with the same methods).

    A device or stream is read by a background thread that keeps only the newest frame
    (see the module doc); a file is read sequentially in ``read()`` (no thread, no frame
    skipped). Timestamps are ``time.monotonic()`` at arrival in both cases.
    """

    def __init__(self, source: int | str | os.PathLike, roi: ROI | Sequence[int] | None = None,
                 fps: float | None = None, frame_size: tuple[int, int] | None = None,
                 timeout_s: float = 2.0, api_preference: int = cv2.CAP_ANY,
                 capture_factory: Callable[[int | str, int], CaptureLike] | None = None
                 ) -> None:
        super().__init__(roi)
        if isinstance(source, os.PathLike):
            source = os.fspath(source)
        if isinstance(source, str) and source.strip().isdigit():
            source = int(source.strip())
        if isinstance(source, bool) or not isinstance(source, (int, str)):
            raise CameraError(f"camera source must be a device index, a video path or a "
                              f"stream URL, got {source!r}")
        if not (timeout_s > 0):
            raise CameraError(f"{_describe(source)}: timeout_s must be > 0, got {timeout_s}")
        self.source = source
        self.timeout_s = float(timeout_s)
        self.api_preference = int(api_preference)
        self._requested_fps = fps
        self.is_file = isinstance(source, str) and Path(source).is_file()
        self._cond = threading.Condition()
        self._latest: np.ndarray | None = None
        self._latest_t = 0.0
        self._seq = 0              # frames the reader has delivered
        self._returned_seq = 0     # the reader's count at the last frame read() returned
        self._dropped = 0
        self._reader_error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._pending: tuple[np.ndarray, float] | None = None

        if capture_factory is None:
            def capture_factory(s: int | str, api: int) -> CaptureLike:
                return _default_capture(s, api, self.timeout_s)
        try:
            cap = capture_factory(source, self.api_preference)
        except Exception as e:  # noqa: BLE001 - any backend failure means: cannot open
            raise CameraError(f"{self.name}: cannot open ({e}); {self._open_hint()}") from e
        if cap is None or not cap.isOpened():
            if cap is not None:
                cap.release()
            raise CameraError(f"{self.name}: cannot open with OpenCV backend "
                              f"{self._api_name()}; {self._open_hint()}")
        self._cap = cap
        if not self.is_file:
            if fps is not None:
                cap.set(cv2.CAP_PROP_FPS, float(fps))
            if frame_size is not None:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, float(frame_size[0]))
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, float(frame_size[1]))
        # Asked once, before the reader starts: VideoCapture is not safe to query while
        # another thread is inside read().
        got = cap.get(cv2.CAP_PROP_FPS)
        self._reported_fps = float(got) if got and math.isfinite(got) and got > 0 else None
        try:
            if self.is_file:
                ok, frame = cap.read()
                if not ok or frame is None:
                    raise CameraError(f"{self.name}: the video holds no readable frame "
                                      f"(codec supported by OpenCV's FFMPEG build?)")
                self._pending = (frame, time.monotonic())
            else:
                self._thread = threading.Thread(target=self._reader, daemon=True,
                                                name=f"camera-reader-{source}")
                self._thread.start()
                frame, t = self._wait_newer(opening=True)
                self._pending = (frame, t)
            self._first_frame(frame)
        except BaseException:
            self.close()
            raise
        if frame_size is not None and self._full_size != tuple(int(v) for v in frame_size):
            log.warning("%s: requested frame size %sx%s, the camera delivers %sx%s",
                        self.name, frame_size[0], frame_size[1], *self._full_size)
        got = self._reported_fps
        if fps is not None and not self.is_file and got and abs(got - fps) > 0.05 * fps:
            log.warning("%s: requested %.1f fps, the driver reports %.1f", self.name, fps, got)

    # ------------------------------------------------------------------ info
    @property
    def name(self) -> str:
        return _describe(getattr(self, "source", "?"))

    @property
    def fps(self) -> float | None:
        """The rate the driver / file reported at opening, else the requested one, else None."""
        if self._reported_fps is not None:
            return self._reported_fps
        return None if self._requested_fps is None else float(self._requested_fps)

    @property
    def frames_delivered(self) -> int:
        """Frames the device delivered to the reader (read or dropped)."""
        return self._seq if not self.is_file else self._frames_read

    @property
    def frames_dropped(self) -> int:
        """Frames overwritten by a newer one before ``read()`` fetched them."""
        return self._dropped

    def _api_name(self) -> str:
        if self.api_preference == cv2.CAP_ANY:
            return "CAP_ANY"
        try:
            return cv2.videoio_registry.getBackendName(self.api_preference)
        except Exception:  # noqa: BLE001 - only for the message
            return str(self.api_preference)

    def _open_hint(self) -> str:
        s = self.source
        if isinstance(s, int):
            return _device_hint(s)
        if s.lower().startswith(STREAM_PREFIXES):
            return ("check the URL, that the stream server is running and reachable, and "
                    "camera.source in the bench YAML")
        if not Path(s).exists():
            return (f"'{s}' is neither a device index nor an existing file nor a stream "
                    f"URL; set camera.source in the bench YAML")
        return "OpenCV cannot decode this file (mp4 / avi with a codec its FFMPEG supports?)"

    # ------------------------------------------------------------------ reader thread
    def _reader(self) -> None:
        """Grab continuously; keep only the newest frame."""
        cap = self._cap
        try:
            while not self._stop.is_set():
                ok, frame = cap.read()
                t = time.monotonic()
                if self._stop.is_set():
                    break
                if not ok or frame is None:
                    time.sleep(0.005)   # a dead device returns at once: do not spin
                    continue
                with self._cond:
                    if self._seq > self._returned_seq:
                        self._dropped += 1
                    self._latest, self._latest_t = frame, t
                    self._seq += 1
                    self._cond.notify_all()
        except BaseException as e:  # noqa: BLE001 - reported by read()
            with self._cond:
                self._reader_error = e
                self._cond.notify_all()
        finally:
            try:
                cap.release()
            except Exception:  # noqa: BLE001
                log.debug("%s: release failed", self.name, exc_info=True)

    def _wait_newer(self, opening: bool = False) -> tuple[np.ndarray, float]:
        with self._cond:
            self._cond.wait_for(
                lambda: self._seq > self._returned_seq or self._reader_error is not None,
                timeout=self.timeout_s)
            if self._seq > self._returned_seq:
                frame, t = self._latest, self._latest_t
                self._returned_seq = self._seq
                self._latest = None
                return frame, t
            err = self._reader_error
        if err is not None:
            raise CameraError(f"{self.name}: the capture failed after {self._seq} frames: "
                              f"{err!r}") from err
        if opening:
            raise CameraError(f"{self.name}: opened, but no frame within {self.timeout_s:.1f} s:"
                              f" check the cable / the exposure time (longer than timeout_s?)"
                              f" / the trigger mode, and that no other program holds the "
                              f"camera")
        raise CameraError(f"{self.name}: no frame for {self.timeout_s:.1f} s (delivered "
                          f"{self._seq} frames): check the cable / the exposure time")

    # ------------------------------------------------------------------ Camera
    def read(self) -> tuple[np.ndarray, float]:
        """The newest frame not yet returned (live) or the next frame (file)."""
        self._check_open()
        if self._pending is not None:
            frame, t = self._pending
            self._pending = None
        elif self.is_file:
            ok, frame = self._cap.read()
            t = time.monotonic()
            if not ok or frame is None:
                raise EndOfStream(f"{self.name}: end of the video after {self._frames_read} "
                                  f"frames (use VideoFileCamera with loop=True to replay)")
        else:
            frame, t = self._wait_newer()
        return self._finish(frame), t

    def close(self, join_s: float = 1.0) -> None:
        """Stop the reader and release the capture.

        A reader stuck inside a blocking ``VideoCapture.read`` (a dead device) releases
        the capture itself when that call returns; ``close`` waits ``join_s`` for it.
        """
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        cap = getattr(self, "_cap", None)
        if self._thread is not None:
            if self._thread is not threading.current_thread():
                self._thread.join(join_s)
            if self._thread.is_alive():
                log.warning("%s: reader still blocked in VideoCapture.read; the device "
                            "is released when that call returns", self.name)
        elif cap is not None:
            cap.release()


# ====================================================================== offline replay


class _Replay(Camera):
    """Shared pacing / looping / media-time logic of the file sources."""

    def __init__(self, roi: ROI | Sequence[int] | None, fps: float, pace: bool,
                 loop: bool) -> None:
        super().__init__(roi)
        self._fps = float(fps)
        if not (math.isfinite(self._fps) and self._fps > 0):
            raise CameraError(f"{self.name}: fps must be > 0, got {fps}")
        self.pace = bool(pace)
        self.loop = bool(loop)
        self.loops = 0
        """Times the replay wrapped around."""
        self._pacer = Pacer(self._fps) if self.pace else None

    @property
    def fps(self) -> float:
        """The replay rate: sets the timestamps ``n / fps`` and, with ``pace``, the speed."""
        return self._fps

    def _deliver(self, frame: np.ndarray) -> tuple[np.ndarray, float]:
        t = self._frames_read / self._fps
        out = self._finish(frame)
        if self._pacer is not None:
            self._pacer.wait()
        return out, t


class VideoFileCamera(_Replay):
    """Offline replay of a recorded video, frame by frame (none skipped).

    Args:
        path: the video (any container / codec OpenCV's FFMPEG reads: avi, mp4 ...).
        roi: ``(x, y, w, h)`` crop, checked against the first frame.
        fps: replay rate; default the file's own (``DEFAULT_VIDEO_FPS`` if it states none).
        pace: sleep so frames come at ``fps`` (rehearse at real speed); else as fast as
            they decode.
        loop: wrap to the first frame at the end; else :class:`EndOfStream`.

    Timestamps: ``n / fps`` with ``n`` the frames delivered since opening.
    """

    def __init__(self, path: str | os.PathLike, roi: ROI | Sequence[int] | None = None,
                 fps: float | None = None, pace: bool = False, loop: bool = False,
                 api_preference: int = cv2.CAP_ANY) -> None:
        self.path = Path(path)
        self.api_preference = int(api_preference)
        self._cap: cv2.VideoCapture | None = None
        self._closed = False
        if not self.path.is_file():
            what = "a folder (use kind 'folder')" if self.path.is_dir() else "missing"
            raise CameraError(f"video '{self.path}' is {what}: set camera.source in the "
                              f"bench YAML to a video file")
        cap = self._open()
        file_fps = cap.get(cv2.CAP_PROP_FPS)
        self.file_fps = float(file_fps) if file_fps and math.isfinite(file_fps) \
            and file_fps > 0 else None
        self._cap = cap
        try:
            super().__init__(roi, fps or self.file_fps or DEFAULT_VIDEO_FPS, pace, loop)
            ok, frame = cap.read()
            if not ok or frame is None:
                raise CameraError(f"video '{self.path}' holds no readable frame (codec "
                                  f"supported by OpenCV's FFMPEG build?)")
            self._pending: np.ndarray | None = _native(frame)
            self._first_frame(self._pending)
        except BaseException:
            self.close()
            raise

    @property
    def name(self) -> str:
        return f"video '{self.path}'"

    def _open(self) -> cv2.VideoCapture:
        cap = cv2.VideoCapture(str(self.path), self.api_preference)
        if not cap.isOpened():
            cap.release()
            raise CameraError(f"video '{self.path}': OpenCV cannot open it (not a video, "
                              f"or a codec its FFMPEG build lacks; try MJPG .avi or mp4)")
        return cap

    def read(self) -> tuple[np.ndarray, float]:
        """The next frame of the file; timestamp ``n / fps``."""
        self._check_open()
        if self._pending is not None:
            frame, self._pending = self._pending, None
            return self._deliver(frame)
        ok, frame = self._cap.read()
        if not ok or frame is None:
            if not self.loop:
                raise EndOfStream(f"video '{self.path}': end of file after "
                                  f"{self._frames_read} frames (loop=False)")
            # Reopen rather than seek: seeking is unreliable with some codecs.
            self._cap.release()
            self._cap = self._open()
            ok, frame = self._cap.read()
            if not ok or frame is None:
                raise CameraError(f"video '{self.path}': no frame after rewinding")
            self.loops += 1
        return self._deliver(_native(frame))

    def close(self) -> None:
        """Release the file."""
        self._closed = True
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class ImageFolderCamera(_Replay):
    """Offline replay of a folder of images, one frame per file.

    Files with the extensions in ``IMAGE_EXTENSIONS`` (png, tif, tiff, jpg, jpeg, bmp;
    case-insensitive) are taken in natural order of their names (``frame_2`` before
    ``frame_10``); other files are ignored. Each image is read as stored
    (``cv2.IMREAD_UNCHANGED``: grey stays grey, colour is BGR, alpha is dropped); 16-bit
    images (TIFFs from scientific cameras) are reduced to uint8 by :func:`to_uint8` with
    ``bit_depth`` (None: per-frame min-max stretch; 12: ``v * 255 / 4095``; 16:
    ``v * 255 / 65535``). Multi-page TIFFs give their first page only. All images must
    have the first one's size.

    Args:
        folder: the folder.
        roi: ``(x, y, w, h)`` crop, checked against the first image.
        fps: the rate the images were recorded at (timestamps ``n / fps``, and the pacing).
        pace, loop: as :class:`VideoFileCamera`.
        bit_depth: scaling of deep images, see above.
    """

    def __init__(self, folder: str | os.PathLike, roi: ROI | Sequence[int] | None = None,
                 fps: float | None = None, pace: bool = False, loop: bool = False,
                 bit_depth: int | None = None) -> None:
        self.folder = Path(folder)
        self._closed = False
        if not self.folder.is_dir():
            what = "a file, not a folder" if self.folder.exists() else "missing"
            raise CameraError(f"image folder '{self.folder}' is {what}: set camera.source in "
                              f"the bench YAML to a folder of images")
        self.files = sorted((p for p in self.folder.iterdir()
                             if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS),
                            key=_natural_key)
        if not self.files:
            raise CameraError(f"image folder '{self.folder}' holds no image files "
                              f"({', '.join(IMAGE_EXTENSIONS)})")
        self.bit_depth = bit_depth
        super().__init__(roi, fps or DEFAULT_FOLDER_FPS, pace, loop)
        self._index = 0
        self._pending: np.ndarray | None = self._load(0)
        self._first_frame(self._pending)

    @property
    def name(self) -> str:
        return f"image folder '{self.folder}'"

    def _load(self, i: int) -> np.ndarray:
        f = self.files[i]
        img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise CameraError(f"{self.name}: cannot read '{f.name}' as an image")
        return _native(img, self.bit_depth)

    def read(self) -> tuple[np.ndarray, float]:
        """The next image; timestamp ``n / fps``."""
        self._check_open()
        if self._pending is not None:
            frame, self._pending = self._pending, None
            self._index = 1
            return self._deliver(frame)
        if self._index >= len(self.files):
            if not self.loop:
                raise EndOfStream(f"{self.name}: end of the {len(self.files)} images "
                                  f"(loop=False)")
            self._index = 0
            self.loops += 1
        frame = self._load(self._index)
        self._index += 1
        return self._deliver(frame)

    def close(self) -> None:
        """Nothing to release; further reads raise."""
        self._closed = True


# ====================================================================== Micro-Manager


class MMCoreCamera(Camera):
    """A Micro-Manager camera through ``pymmcore-plus`` (extra ``mmcore``).

    Loads ``config_file`` (a Micro-Manager ``.cfg``; None: the demo config
    ``MMConfig_demo.cfg`` of the Micro-Manager install ``pymmcore_plus`` finds, see
    ``mmcore install`` and ``MICROMANAGER_PATH``), sets the exposure, and runs a
    continuous sequence acquisition into Micro-Manager's circular buffer. ``read()``
    waits (polling every ~1 ms) for at least one new image, drains the buffer and
    returns the newest (older ones count as ``frames_dropped``), so the policy never acts
    on stale frames. Timestamp: ``time.monotonic()`` when the image was found.

    Deeper images are reduced by :func:`to_uint8` with ``bit_depth`` (default: the
    camera's ``getImageBitDepth()``, a fixed scaling); RGB32 colour images become BGR.
    The ROI is a software crop; a hardware ROI belongs in the ``.cfg``.

    Args:
        config_file: Micro-Manager ``.cfg`` (None: the demo config).
        exposure_ms: camera exposure (None: as the config leaves it).
        roi: ``(x, y, w, h)`` crop, checked against the first image.
        fps: requested rate as the sequence interval ``1000 / fps`` ms (best effort;
            many cameras run as fast as the exposure allows).
        timeout_s: longest wait for an image before :class:`CameraError`.
        camera_label: which camera device of the config (None: the core's current).
        mm_path: Micro-Manager folder with the device adapters (None: pymmcore-plus finds).
        bit_depth: see above.
        core: an existing ``CMMCorePlus`` (or an object with its methods) to use instead
            of creating one; the config is still loaded when ``config_file`` is given.
    """

    def __init__(self, config_file: str | os.PathLike | None = None,
                 exposure_ms: float | None = None, roi: ROI | Sequence[int] | None = None,
                 fps: float | None = None, timeout_s: float = 2.0,
                 camera_label: str | None = None, mm_path: str | None = None,
                 bit_depth: int | None = None, core: Any = None) -> None:
        super().__init__(roi)
        self._core = None
        self._running = False
        self.config_file = None if config_file is None else str(config_file)
        self.timeout_s = float(timeout_s)
        self._fps = fps
        self._dropped = 0
        if not (self.timeout_s > 0):
            raise CameraError(f"{self.name}: timeout_s must be > 0, got {timeout_s}")
        if self.config_file is not None and not Path(self.config_file).is_file():
            raise CameraError(f"{self.name}: config file '{self.config_file}' does not "
                              f"exist: set camera.source in the bench YAML to the "
                              f"Micro-Manager .cfg of this microscope")
        if core is None:
            try:
                from pymmcore_plus import CMMCorePlus
            except ImportError as e:
                raise CameraError(f"{self.name}: Micro-Manager support needs pymmcore-plus:"
                                  f" {MMCORE_INSTALL} (then `mmcore install` for the "
                                  f"device adapters)") from e
            try:
                core = CMMCorePlus(mm_path) if mm_path else CMMCorePlus()
            except Exception as e:  # noqa: BLE001
                raise CameraError(f"{self.name}: cannot start Micro-Manager's core: {e}"
                                  ) from e
            load = self.config_file or "MMConfig_demo.cfg"
        else:
            load = self.config_file
        self._core = core
        try:
            if load is not None:
                try:
                    core.loadSystemConfiguration(load)
                except Exception as e:  # noqa: BLE001
                    raise CameraError(
                        f"{self.name}: cannot load '{load}': {e}. Are Micro-Manager's device "
                        f"adapters installed (`mmcore install`, or MICROMANAGER_PATH), is the "
                        f"camera on, and is no other program (Micro-Manager GUI) holding it?"
                    ) from e
            if camera_label:
                core.setCameraDevice(camera_label)
            self.camera_label = core.getCameraDevice()
            if not self.camera_label:
                raise CameraError(f"{self.name}: the configuration defines no camera "
                                  f"device (set Core-Camera in the .cfg or camera_label)")
            if exposure_ms is not None:
                core.setExposure(float(exposure_ms))
            self.bit_depth = bit_depth or int(core.getImageBitDepth()) or None
            interval = 1000.0 / fps if fps else 0.0
            core.startContinuousSequenceAcquisition(interval)
            self._running = True
            frame, t = self._wait_image(opening=True)
            self._pending: tuple[np.ndarray, float] | None = (frame, t)
            self._first_frame(frame)
        except BaseException:
            self.close()
            raise

    @property
    def name(self) -> str:
        return f"Micro-Manager camera '{getattr(self, 'config_file', None) or 'demo config'}'"

    @property
    def fps(self) -> float | None:
        """The requested rate, else ``1000 / exposure`` (an upper bound), else None."""
        if self._fps:
            return float(self._fps)
        try:
            exp = float(self._core.getExposure())
        except Exception:  # noqa: BLE001
            return None
        return 1000.0 / exp if exp > 0 else None

    @property
    def frames_dropped(self) -> int:
        """Images drained from the buffer without being returned."""
        return self._dropped

    def _convert(self, img: np.ndarray) -> np.ndarray:
        img = np.asarray(img)
        if img.dtype == np.uint32 and img.ndim == 2:       # RGB32: B, G, R, A bytes
            img = img.view(np.uint8).reshape(*img.shape, 4)[:, :, :3]
            return np.ascontiguousarray(img)
        return _native(img, self.bit_depth if img.dtype != np.uint8 else None)

    def _wait_image(self, opening: bool = False) -> tuple[np.ndarray, float]:
        core = self._core
        deadline = time.monotonic() + self.timeout_s
        while True:
            n = int(core.getRemainingImageCount())
            if n > 0:
                # Pop the n images present now (not "until empty": a fast camera could
                # keep the loop chasing); the last one popped is the newest.
                for _ in range(n - 1):
                    core.popNextImage()
                img = core.popNextImage()
                self._dropped += n - 1
                return self._convert(img), time.monotonic()
            if time.monotonic() >= deadline:
                what = ("started, but no image" if opening else
                        f"no frame for {self.timeout_s:.1f} s (delivered "
                        f"{self._frames_read + self._dropped} frames)")
                raise CameraError(f"{self.name}: {what}: check the cable / the exposure "
                                  f"time / the trigger mode")
            time.sleep(0.001)

    def read(self) -> tuple[np.ndarray, float]:
        """The newest image; timestamp ``time.monotonic()`` when it was found."""
        self._check_open()
        if self._pending is not None:
            frame, t = self._pending
            self._pending = None
        else:
            frame, t = self._wait_image()
        return self._finish(frame), t

    def close(self) -> None:
        """Stop the sequence acquisition (the core and its devices stay loaded)."""
        if self._closed:
            return
        self._closed = True
        if self._core is not None and self._running:
            try:
                self._core.stopSequenceAcquisition()
            except Exception:  # noqa: BLE001
                log.warning("%s: stopSequenceAcquisition failed", self.name, exc_info=True)
            self._running = False


# ====================================================================== factory


def _is_stream(source: object) -> bool:
    return isinstance(source, str) and source.strip().lower().startswith(STREAM_PREFIXES)


def open_camera(source: int | str | os.PathLike | None, kind: str = "auto",
                roi: ROI | Sequence[int] | dict | None = None, fps: float | None = None,
                timeout_s: float = 2.0, **kw: Any) -> Camera:
    """Open the camera that ``camera.source`` / ``camera.kind`` of the bench YAML name.

    ``kind``:
        * ``auto``: an int or digit string -> live OpenCV device; a URL (rtsp://,
          http:// ...) -> OpenCV stream; a ``.cfg`` file -> Micro-Manager; a folder ->
          image folder; another existing file -> video replay.
        * ``opencv`` (:class:`OpenCVCamera`), ``video`` (:class:`VideoFileCamera`),
          ``folder`` (:class:`ImageFolderCamera`), ``mmcore`` (:class:`MMCoreCamera`;
          ``source`` is the ``.cfg``, or None / ``"demo"`` for the demo config).

    ``fps`` is the requested rate for live sources and the replay rate for files;
    ``timeout_s`` applies to live sources. Other keywords go to the class (``pace``,
    ``loop``, ``bit_depth``, ``frame_size``, ``api_preference``, ``exposure_ms`` ...).
    """
    kind = (kind or "auto").lower()
    if kind not in KINDS:
        raise CameraError(f"camera kind '{kind}' unknown: use one of {', '.join(KINDS)}")
    if isinstance(source, os.PathLike):
        source = os.fspath(source)
    if kind == "auto":
        kind = _guess_kind(source)
    if kind == "opencv":
        return OpenCVCamera(source, roi=roi, fps=fps, timeout_s=timeout_s, **kw)
    if kind == "video":
        return VideoFileCamera(_path(source, kind), roi=roi, fps=fps, **kw)
    if kind == "folder":
        return ImageFolderCamera(_path(source, kind), roi=roi, fps=fps, **kw)
    cfg = None if source is None or str(source).lower() == "demo" else source
    return MMCoreCamera(cfg, roi=roi, fps=fps, timeout_s=timeout_s, **kw)


def _path(source: object, kind: str) -> str:
    if not isinstance(source, str) or not source:
        raise CameraError(f"camera kind '{kind}' needs a path as camera.source, got {source!r}")
    return source


def _guess_kind(source: object) -> str:
    """The kind for ``auto``; :class:`CameraError` when the source matches none."""
    if isinstance(source, bool):
        pass
    elif isinstance(source, (int, np.integer)):
        return "opencv"
    elif isinstance(source, str):
        s = source.strip()
        if s.isdigit() or _is_stream(s):
            return "opencv"
        p = Path(s)
        if p.is_dir():
            return "folder"
        if p.is_file():
            return "mmcore" if p.suffix.lower() == ".cfg" else "video"
        if s.lower() == "demo":
            return "mmcore"
    raise CameraError(
        f"camera source {source!r} is not a device index, an existing folder, video file or "
        f"Micro-Manager .cfg, nor a stream URL (rtsp://, http://): fix camera.source in the "
        f"bench YAML, or set camera.kind to one of {', '.join(KINDS[1:])}")
