"""From a live microscope frame to the observation the simulator gives (Algorithm 1).

``Pipeline.process(frame) -> Observation``: grey conversion, tracking (CSRT checked by
detection, re-detection when lost, see :mod:`microdreamer.vision.track`), the cleaned
frame (the chip region with the walls blanked), the robot's position in frame px and in
layout-mask px through the :class:`Calibration`, its size (area, box: the paper's
bubble_size) and the processed 64x64 view drawn by exactly
:class:`microdreamer.render.ProcessedView`, so that one policy runs on both.

The observation dict (:meth:`Observation.as_env_obs`) matches the environments':
``image`` (64, 64, 3) uint8, ``agent_xy`` and ``target_xy`` float32 (2,) = mask px
divided by the mask's (W, H).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from microdreamer.layouts import Layout
from microdreamer.render import ProcessedView
from microdreamer.vision.detect import Detector, DetectorConfig
from microdreamer.vision.track import RobotTracker, Status, TrackResult, as_gray


@dataclass(frozen=True)
class Calibration:
    """Where the chip is in the camera frame, and the camera's scale.

    Attributes:
        um_per_px: micrometres per camera (frame) pixel.
        crop: (x, y, w, h) of the chip region in the (de-rotated) frame, or None for
            the whole frame.
        rotation_deg: rotation of the chip in the frame, counter-clockwise, about the
            crop centre; the chip image is de-rotated by it.
    """

    um_per_px: float = 1.0
    crop: tuple[int, int, int, int] | None = None
    rotation_deg: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.um_per_px) and self.um_per_px > 0):
            raise ValueError(f"Calibration.um_per_px must be > 0, got {self.um_per_px}")
        if self.crop is not None and (len(self.crop) != 4 or min(self.crop[2:]) < 1):
            raise ValueError(f"Calibration.crop must be (x, y, w, h) with w, h >= 1, "
                             f"got {self.crop}")

    def chip_size(self, frame_size: tuple[int, int]) -> tuple[int, int]:
        """(w, h) of the chip image for frames of ``frame_size`` (w, h)."""
        return (int(self.crop[2]), int(self.crop[3])) if self.crop else frame_size

    def frame_to_chip_matrix(self, frame_size: tuple[int, int]) -> np.ndarray:
        """2x3 affine matrix mapping frame px to chip px (pixel centres at integers)."""
        fw, fh = frame_size
        x, y, w, h = self.crop if self.crop else (0, 0, fw, fh)
        cx, cy = x + w / 2 - 0.5, y + h / 2 - 0.5
        th = math.radians(self.rotation_deg)
        c, s = math.cos(th), math.sin(th)
        # De-rotate about the crop centre, then move the crop's corner to the origin.
        rot = np.array([[c, -s], [s, c]])
        off = np.array([w / 2 - 0.5, h / 2 - 0.5]) - rot @ np.array([cx, cy])
        return np.hstack([rot, off[:, None]])

    def apply(self, frame: np.ndarray) -> np.ndarray:
        """The chip image: the frame cropped (and de-rotated)."""
        fh, fw = frame.shape[:2]
        if self.rotation_deg == 0.0:
            if self.crop is None:
                return frame
            x, y, w, h = self.crop
            return frame[max(0, y):y + h, max(0, x):x + w]
        m = self.frame_to_chip_matrix((fw, fh))
        return cv2.warpAffine(frame, m, self.chip_size((fw, fh)), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REPLICATE)


@dataclass
class Observation:
    """What the pipeline makes of one frame.

    Attributes:
        image: (64, 64, 3) uint8 processed view (walls black, free white, robot blue,
            target red), as the simulator renders it.
        agent_xy, target_xy: float32 (2,) positions / mask (W, H); when the robot is
            lost ``agent_xy`` holds its last known position (``status`` says so).
        status: tracking / lost / re-acquired.
        robot_frame_xy: (x, y) frame px, None when lost.
        robot_mask_xy: (x, y) layout-mask px, None when lost.
        area: cluster area in frame px (bubble_size); 0 when lost.
        bbox: (x, y, w, h) frame px, None when lost.
        cleaned: grey chip image with the walls blanked white (None if disabled).
        timing_ms: per-stage milliseconds (``track``, ``view``, ``total``).
        frame_index: index of the frame in the stream.
        error: why the frame was unusable, or None.
    """

    image: np.ndarray
    agent_xy: np.ndarray
    target_xy: np.ndarray
    status: Status
    robot_frame_xy: np.ndarray | None
    robot_mask_xy: np.ndarray | None
    area: float
    bbox: tuple[int, int, int, int] | None
    cleaned: np.ndarray | None
    timing_ms: dict[str, float] = field(default_factory=dict)
    frame_index: int = 0
    error: str | None = None

    def as_env_obs(self) -> dict[str, np.ndarray]:
        """The Gymnasium observation dict: ``image``, ``agent_xy``, ``target_xy``."""
        return {"image": self.image, "agent_xy": self.agent_xy, "target_xy": self.target_xy}


class Pipeline:
    """Camera frames of one chip -> observations.

    Args:
        layout: the chip's layout (from segmentation of a photo of this chip, or a
            drawn mask registered to the camera by ``calibration``).
        calibration: frame -> chip region; the chip region spans the whole layout mask.
        frame_size: (w, h) of the camera frames; None = taken from the first frame.
        target_xy: target in layout-mask px (None: none drawn; ``set_target`` later).
        robot_radius_px: robot radius in mask px for the processed view; None = from
            the measured cluster area.
        target_radius_px: target radius in mask px for the processed view.
        detector_config: detection settings (frame px).
        clean: compute the cleaned frame.
        view_size: side of the processed view (the paper's 64).
        tracker_kw: passed to :class:`RobotTracker`.
    """

    def __init__(self, layout: Layout, calibration: Calibration | None = None,
                 frame_size: tuple[int, int] | None = None,
                 target_xy: np.ndarray | None = None, robot_radius_px: float | None = None,
                 target_radius_px: float = 4.0, detector_config: DetectorConfig | None = None,
                 clean: bool = True, view_size: int = 64, **tracker_kw) -> None:
        self.layout = layout
        self.calibration = calibration or Calibration(um_per_px=layout.um_per_px)
        self.view = ProcessedView(layout.mask, size=view_size)
        self.robot_radius_px = robot_radius_px
        self.target_radius_px = float(target_radius_px)
        self.clean = clean
        self._detector_config = detector_config or DetectorConfig()
        self._tracker_kw = tracker_kw
        self.target_xy = None if target_xy is None else np.asarray(target_xy, np.float64)
        self._last_mask_xy: np.ndarray | None = None
        self._frame_size: tuple[int, int] | None = None
        self._frame_index = -1
        self.tracker: RobotTracker | None = None
        self._view_buf = np.empty_like(self.view.background)
        if frame_size is not None:
            self._setup(tuple(int(v) for v in frame_size))

    # ------------------------------------------------------------------ geometry
    def _setup(self, frame_size: tuple[int, int]) -> None:
        self._frame_size = frame_size
        cal = self.calibration
        cw, ch = cal.chip_size(frame_size)
        mh, mw = self.layout.mask.shape
        sx, sy = mw / cw, mh / ch
        # frame -> chip -> mask (mask px centres at integers: m = (c + .5) s - .5).
        a = cal.frame_to_chip_matrix(frame_size)
        s = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5]])
        m = s[:, :2] @ a
        m[:, 2] += s[:, 2]
        self.frame_to_mask_matrix = m
        self.mask_per_frame_px = math.sqrt(abs(np.linalg.det(self.frame_to_mask_matrix[:, :2])))
        fw, fh = frame_size
        # The channel at frame resolution, for the detector's in-channel check.
        self.free_frame = cv2.warpAffine(self.layout.mask.astype(np.uint8),
                                         self.frame_to_mask_matrix, (fw, fh),
                                         flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                         borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
        self.tracker = RobotTracker(Detector(self._detector_config, self.free_frame),
                                    **self._tracker_kw)
        wall = (~self.layout.mask).astype(np.uint8) * 255
        self._wall_chip = cv2.resize(wall, (cw, ch), interpolation=cv2.INTER_NEAREST)

    def frame_to_mask(self, xy: np.ndarray) -> np.ndarray:
        """Frame px (..., 2) -> layout-mask px."""
        m = self.frame_to_mask_matrix
        xy = np.asarray(xy, np.float64)
        return xy @ m[:, :2].T + m[:, 2]

    def mask_to_frame(self, xy: np.ndarray) -> np.ndarray:
        """Layout-mask px (..., 2) -> frame px."""
        m = self.frame_to_mask_matrix
        inv = np.linalg.inv(m[:, :2])
        return (np.asarray(xy, np.float64) - m[:, 2]) @ inv.T

    def set_target(self, target_xy: np.ndarray | None) -> None:
        """Set the target (layout-mask px); None removes it."""
        self.target_xy = None if target_xy is None else np.asarray(target_xy, np.float64)

    def reset(self) -> None:
        """Forget the robot (new episode): the next frame re-detects it."""
        if self.tracker is not None:
            self.tracker.reset()
        self._last_mask_xy = None

    # ------------------------------------------------------------------ per frame
    def process(self, frame: np.ndarray | None) -> Observation:
        """One frame -> :class:`Observation`; a bad frame gives status ``lost``."""
        t0 = time.perf_counter()
        self._frame_index += 1
        gray, err = as_gray(frame)
        if gray is not None and self._frame_size is None:
            self._setup((gray.shape[1], gray.shape[0]))
        if gray is None or self.tracker is None:
            res = TrackResult(Status.LOST, None, None, 0.0, 0.0, "none", err)
        elif (gray.shape[1], gray.shape[0]) != self._frame_size:
            res = TrackResult(Status.LOST, None, None, 0.0, 0.0, "none",
                              f"frame size {gray.shape[1]}x{gray.shape[0]} differs from the "
                              f"calibrated {self._frame_size[0]}x{self._frame_size[1]}")
        else:
            res = self.tracker.update(gray)
        t1 = time.perf_counter()
        mask_xy = None if res.center is None else self.frame_to_mask(res.center)
        if mask_xy is not None:
            self._last_mask_xy = mask_xy
        if self.robot_radius_px is not None:
            r_mask = self.robot_radius_px
        else:
            r_mask = math.sqrt(max(res.area, 1.0) / math.pi) * self.mask_per_frame_px
        img = self.view.render(mask_xy, r_mask, self.target_xy, self.target_radius_px,
                               out=self._view_buf).copy()
        t2 = time.perf_counter()
        cleaned = None
        if self.clean and gray is not None and res.error is None:
            chip = self.calibration.apply(gray)
            if chip.shape == self._wall_chip.shape:
                cleaned = cv2.max(chip, self._wall_chip)
        h, w = self.layout.mask.shape
        norm = np.array([w, h], np.float64)
        last = self._last_mask_xy if self._last_mask_xy is not None else np.zeros(2)
        agent = (last / norm).astype(np.float32)
        target = (np.zeros(2) if self.target_xy is None else self.target_xy / norm)
        t3 = time.perf_counter()
        timing = {"track": (t1 - t0) * 1e3, "view": (t2 - t1) * 1e3,
                  "clean": (t3 - t2) * 1e3, "total": (t3 - t0) * 1e3}
        return Observation(img, agent, target.astype(np.float32), res.status, res.center,
                           mask_xy, res.area, res.bbox, cleaned, timing, self._frame_index,
                           res.error)
