"""Rendering of the processed observation the policy sees.

The processed view is the lab's: walls black, free channel white, the robot a blue disk
and the target a red disk, letterboxed into a square of ``size`` x ``size`` RGB pixels.
The simulator renders it from the true state and the bench from the tracked state, with
this one function, so that a policy runs unchanged on both.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

ROBOT_RGB = (0, 0, 255)
TARGET_RGB = (255, 0, 0)
WALL_RGB = (0, 0, 0)
FREE_RGB = (255, 255, 255)
_SHIFT = 4  # cv2 fixed-point bits: sub-pixel disk centres and radii


@dataclass(frozen=True)
class ViewTransform:
    """Maps mask pixel coordinates (x, y) to continuous view coordinates.

    Mask pixel ``i`` covers ``[i - 0.5, i + 0.5)``; view pixel ``j`` covers ``[j, j + 1)``,
    so ``view = (mask + 0.5) * scale + offset``.
    """

    scale: float
    offset_x: float
    offset_y: float
    size: int

    @classmethod
    def fit(cls, mask_shape: tuple[int, int], size: int) -> ViewTransform:
        """Letterbox a mask of ``(H, W)`` into a ``size`` x ``size`` view, centred."""
        h, w = mask_shape
        scale = size / max(h, w)
        return cls(scale, (size - w * scale) / 2, (size - h * scale) / 2, size)

    def apply(self, xy: np.ndarray) -> np.ndarray:
        """Mask pixel coordinates (..., 2) to view coordinates."""
        xy = np.asarray(xy, dtype=np.float64)
        return np.stack([(xy[..., 0] + 0.5) * self.scale + self.offset_x,
                         (xy[..., 1] + 0.5) * self.scale + self.offset_y], axis=-1)

    def invert(self, view_xy: np.ndarray) -> np.ndarray:
        """Continuous view coordinates (..., 2) back to mask pixel coordinates."""
        v = np.asarray(view_xy, dtype=np.float64)
        return np.stack([(v[..., 0] - self.offset_x) / self.scale - 0.5,
                         (v[..., 1] - self.offset_y) / self.scale - 0.5], axis=-1)


class ProcessedView:
    """Renders the processed view of one layout mask; the background is drawn once.

    Args:
        mask: bool (H, W) free-space mask.
        size: side of the square view in pixels (the paper's 64).
    """

    def __init__(self, mask: np.ndarray, size: int = 64) -> None:
        mask = np.asarray(mask, dtype=bool)
        self.transform = ViewTransform.fit(mask.shape, size)
        t = self.transform
        h, w = mask.shape
        # A view pixel is free when more than half of the mask area it covers is free.
        nw, nh = max(1, round(w * t.scale)), max(1, round(h * t.scale))
        interp = cv2.INTER_AREA if t.scale < 1 else cv2.INTER_LINEAR
        small = cv2.resize(mask.astype(np.float32), (nw, nh), interpolation=interp)
        free = np.zeros((size, size), np.float32)
        oy, ox = int(round(t.offset_y)), int(round(t.offset_x))
        free[oy:oy + nh, ox:ox + nw] = small[: size - oy, : size - ox]
        self.free = free > 0.5
        self.background = np.where(self.free[..., None], np.uint8(255), np.uint8(0)).repeat(3, 2)
        self.background = np.ascontiguousarray(self.background)
        self.size = size

    def render(self, robot_xy: np.ndarray | None, robot_radius_px: float,
               target_xy: np.ndarray | None, target_radius_px: float,
               out: np.ndarray | None = None) -> np.ndarray:
        """Draw robot (blue) and target (red) over the channel; positions in mask px.

        ``robot_xy=None`` (robot not tracked) draws no robot. Returns (size, size, 3) uint8.
        """
        img = out if out is not None else np.empty_like(self.background)
        np.copyto(img, self.background)
        if target_xy is not None:
            self._disk(img, target_xy, target_radius_px, TARGET_RGB)
        if robot_xy is not None:
            self._disk(img, robot_xy, robot_radius_px, ROBOT_RGB)
        return img

    def _disk(self, img: np.ndarray, xy, radius_px: float, rgb: tuple[int, int, int]) -> None:
        # Plain-float arithmetic (this runs every env step); cv2 draws at pixel centres,
        # half a pixel before the continuous view coordinate.
        t, k = self.transform, 1 << _SHIFT
        vx = (float(xy[0]) + 0.5) * t.scale + t.offset_x - 0.5
        vy = (float(xy[1]) + 0.5) * t.scale + t.offset_y - 0.5
        r = max(radius_px * t.scale, 1.0)
        cv2.circle(img, (int(round(vx * k)), int(round(vy * k))), int(round(r * k)), rgb,
                   thickness=-1, lineType=cv2.LINE_8, shift=_SHIFT)
