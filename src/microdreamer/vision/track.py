"""Tracking of the microrobot: OpenCV's CSRT, checked against detection every frame.

Per frame (:meth:`RobotTracker.update`):

1. CSRT (opencv-contrib) predicts the cluster's box from the last one; it is run with
   a small template (``template_size``) so that its cost stays ~2 ms whatever the
   frame size (CSRT crops and rescales a padded patch around the box);
2. the prediction is *validated* by a cheap detection in a window around it: a
   cluster there, near the prediction, is the robot; its centroid (sub-pixel, unlike
   CSRT's integer box) is the reported position, and CSRT is re-initialised when it
   has drifted from it;
3. no cluster near the prediction (an abrupt jump, CSRT locked on debris, an
   occluder): **re-detection** over the whole frame in the same frame; found: status
   ``re-acquired`` and CSRT restarts on it; not found: status ``lost`` (no position),
   and every later frame re-detects until the robot is back.

Bad frames (None, empty, black, of another size than the first) give ``lost`` with
the reason in ``TrackResult.error``; they never raise.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from enum import StrEnum

import cv2
import numpy as np

from microdreamer.vision.detect import Detection, Detector


class Status(StrEnum):
    """Tracking state of one frame (``str(status)`` is its value)."""

    TRACKING = "tracking"
    LOST = "lost"
    REACQUIRED = "re-acquired"


@dataclass
class TrackResult:
    """The tracker's answer for one frame.

    Attributes:
        status: tracking / lost / re-acquired.
        center: (x, y) frame px, None when lost.
        bbox: (x, y, w, h) frame px, None when lost.
        area: cluster area px (0 when lost).
        ms: processing time of this frame (milliseconds).
        source: ``"csrt+detect"`` (validated), ``"redetect"`` or ``"none"``.
        error: why the frame could not be used, or None.
    """

    status: Status
    center: np.ndarray | None
    bbox: tuple[int, int, int, int] | None
    area: float
    ms: float
    source: str = "none"
    error: str | None = None


def create_csrt(template_size: int = 48, scales: int = 5):
    """A CSRT tracker tuned for speed (small template, few scales, HOG + grey)."""
    if not hasattr(cv2, "TrackerCSRT"):
        raise RuntimeError("OpenCV's CSRT tracker is missing: install "
                           "opencv-contrib-python-headless (not plain opencv-python)")
    params = cv2.TrackerCSRT_Params()
    params.template_size = int(template_size)
    params.number_of_scales = int(scales)
    params.use_segmentation = False  # its colour histogram segmentation costs ~8 ms
    params.use_color_names = False
    params.use_gray = True
    params.use_hog = True
    return cv2.TrackerCSRT.create(params)


def as_gray(frame: np.ndarray | None) -> tuple[np.ndarray | None, str | None]:
    """Grey uint8 view of a frame, or ``(None, reason)`` for an unusable one."""
    if frame is None:
        return None, "no frame (camera or file returned nothing)"
    f = np.asarray(frame)
    if f.size == 0 or f.ndim not in (2, 3) or min(f.shape[:2]) < 8:
        return None, f"unusable frame of shape {f.shape}"
    if f.ndim == 3:
        if f.shape[2] == 1:
            f = f[..., 0]
        elif f.shape[2] in (3, 4):
            if f.dtype != np.uint8:
                f = np.clip(f, 0, 255).astype(np.uint8)
            f = cv2.cvtColor(f, cv2.COLOR_BGRA2GRAY if f.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
        else:
            return None, f"frame with {f.shape[2]} channels"
    if f.dtype != np.uint8:
        if not np.isfinite(f).all():
            return None, "frame holds NaN/inf"
        f = np.clip(f, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(f), None


class RobotTracker:
    """CSRT tracking of the bubble cluster with detection checks and re-detection.

    Args:
        detector: the cluster detector (holds the channel mask and area threshold).
        template_size: CSRT template side (px); smaller is faster.
        window: half-size of the validation window in robot radii.
        gate: a detection validates the prediction when within ``gate`` robot radii.
        reinit_px: re-initialise CSRT when it drifts this far from the detection.
        use_csrt: False tracks by local detection only (ablation).
    """

    def __init__(self, detector: Detector | None = None, template_size: int = 48,
                 window: float = 3.0, gate: float = 1.0, reinit_px: float = 2.0,
                 use_csrt: bool = True) -> None:
        self.detector = detector or Detector()
        self.template_size = template_size
        self.window = window
        self.gate = gate
        self.reinit_px = reinit_px
        self.use_csrt = use_csrt
        self.reset()

    def reset(self) -> None:
        """Forget the robot: the next frame re-detects over the whole frame."""
        self._csrt = None
        self._last: Detection | None = None
        self._shape: tuple[int, int] | None = None
        self._radius: float | None = self.detector.config.robot_radius_px
        self._ever = False
        self.frame_index = -1

    # ------------------------------------------------------------------ internals
    def _learn_radius(self, det: Detection) -> None:
        r = det.radius
        self._radius = r if self._radius is None else 0.9 * self._radius + 0.1 * r
        cfg = self.detector.config
        cfg.robot_radius_px = self._radius
        # Stray bubbles and debris are much smaller than the robot: tighten the
        # area check to a fraction of the robot's own area (never below the user's).
        self._min_area = max(cfg.area_threshold, 0.3 * math.pi * self._radius ** 2)

    def _start_csrt(self, img: np.ndarray, det: Detection) -> None:
        if not self.use_csrt:
            return
        self._csrt = create_csrt(self.template_size)
        x, y, w, h = det.bbox
        # A little context around the cluster helps CSRT's correlation filter.
        pad = max(2, int(0.15 * max(w, h)))
        box = (max(0, x - pad), max(0, y - pad), w + 2 * pad, h + 2 * pad)
        try:
            self._csrt.init(img, box)
        except cv2.error:
            self._csrt = None

    def _accept(self, found: list[Detection]) -> list[Detection]:
        min_area = getattr(self, "_min_area", 0.0)
        return [d for d in found if d.area >= min_area]

    def _window(self, c: np.ndarray) -> tuple[int, int, int, int]:
        r = self._radius or 10.0
        half = self.window * r + 4
        return (int(c[0] - half), int(c[1] - half), int(2 * half) + 1, int(2 * half) + 1)

    # ------------------------------------------------------------------ API
    def update(self, frame: np.ndarray | None) -> TrackResult:
        """Track the robot in one frame (grey or BGR); never raises on bad frames."""
        t0 = time.perf_counter()
        self.frame_index += 1
        gray, err = as_gray(frame)
        if gray is None or err is not None:
            return self._lost(t0, err)
        if self._shape is None:
            self._shape = gray.shape
        elif gray.shape != self._shape:
            return self._lost(t0, f"frame size {gray.shape[1]}x{gray.shape[0]} differs from "
                                  f"the stream's {self._shape[1]}x{self._shape[0]}")
        if int(gray.max()) < 16:
            return self._lost(t0, "black frame (lamp off or shutter closed)")
        was_lost = self._last is None
        if self._last is not None:
            pred = self._last.center
            if self._csrt is not None:
                try:
                    ok, box = self._csrt.update(gray)
                except cv2.error:
                    ok, box = False, None
                if ok:
                    pred = np.array([box[0] + box[2] / 2 - 0.5, box[1] + box[3] / 2 - 0.5])
            # Validate with a detection around the prediction and the last position.
            found = self._accept(self.detector.detect(gray, self._window(pred)))
            best = _nearest(found, pred, self.gate * (self._radius or 10.0) + 3.0)
            if best is None and self._last is not None:
                best = _nearest(found, self._last.center,
                                self.gate * (self._radius or 10.0) + 3.0)
            if best is not None:
                drift = float(np.hypot(*(best.center - pred)))
                # Re-initialising costs as much as an update: only when CSRT drifted.
                if self._csrt is None or drift > max(self.reinit_px, 0.3 * (self._radius or 0)):
                    self._start_csrt(gray, best)
                self._last = best
                self._learn_radius(best)
                return self._result(t0, Status.TRACKING, best, "csrt+detect")
        # Re-detection over the whole frame (first frame, jump, CSRT failure, loss).
        found = self._accept(self.detector.detect(gray))
        if not found:
            self._last = None
            self._csrt = None
            return self._lost(t0, None)
        best = found[0]
        self._last = best
        self._learn_radius(best)
        self._start_csrt(gray, best)
        status = Status.REACQUIRED if (self._ever or not was_lost) else Status.TRACKING
        self._ever = True
        return self._result(t0, status, best, "redetect")

    def _result(self, t0: float, status: Status, det: Detection, source: str) -> TrackResult:
        self._ever = True
        return TrackResult(status, det.center.copy(), det.bbox, det.area,
                           (time.perf_counter() - t0) * 1e3, source)

    def _lost(self, t0: float, err: str | None) -> TrackResult:
        # A bad frame (err set) says nothing about the robot: the last state is kept,
        # so a single dropped frame does not force a re-detection.
        return TrackResult(Status.LOST, None, None, 0.0, (time.perf_counter() - t0) * 1e3,
                           "none", err)


def _nearest(found: list[Detection], c: np.ndarray, gate: float) -> Detection | None:
    best, best_d = None, gate
    for d in found:
        dist = float(np.hypot(*(d.center - c)))
        if dist <= best_d:
            best, best_d = d, dist
    return best
