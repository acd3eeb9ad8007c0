"""Detection of the microrobot: a dark bubble cluster on the bright field.

The paper's recipe (adaptive thresholding, closing, connected components) with the
checks a live bench needs:

1. local background = a grey dilation (max filter) wider than the cluster, so the
   threshold adapts to uneven illumination and does not sink inside a big dark blob as
   a box mean would;
2. dark = darker than ``dark_ratio`` of the local background;
3. an opening (a few px) cuts the thin channel outlines, fibres and noise that touch the
   cluster, a closing fills the bright bubble centres (internal texture);
4. connected components; keep those with ``area >= area_threshold`` (the paper's
   bubble_size check), compact (fill ratio, aspect), not huge (an occluder or a
   shadow) and lying in the channel when a free-space mask is known.

Positions are ``(x, y)`` in frame px with pixel centres at integers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class Detection:
    """One dark cluster.

    Attributes:
        center: (x, y) centroid in frame px (float64).
        bbox: (x, y, w, h) integer bounding box in frame px.
        area: pixel count of the cluster (the paper's bubble_size).
    """

    center: np.ndarray
    bbox: tuple[int, int, int, int]
    area: float

    @property
    def radius(self) -> float:
        """Equivalent-disk radius (px)."""
        return math.sqrt(self.area / math.pi)


@dataclass
class DetectorConfig:
    """Detector settings (frame px).

    Attributes:
        area_threshold: minimum cluster area (the paper's area_threshold); smaller dark
            spots are debris or stray bubbles.
        max_area_frac: clusters above this fraction of the frame are rejected.
        dark_ratio: a pixel is dark below this fraction of its local background.
        robot_radius_px: expected radius, sizes the background window and the opening;
            None = unknown (a default window; the tracker learns it on acquisition).
        min_fill: minimum area / bbox-area (rejects fibres and outline pieces).
        max_aspect: maximum bbox aspect ratio.
    """

    area_threshold: float = 40.0
    max_area_frac: float = 0.05
    dark_ratio: float = 0.62
    robot_radius_px: float | None = None
    min_fill: float = 0.4
    max_aspect: float = 2.5


class Detector:
    """Finds dark clusters in grey frames.

    Args:
        config: settings.
        free_mask: optional bool (H, W) channel mask at frame resolution; clusters whose
            centre lies outside it (dilated by a few px) are rejected.
    """

    def __init__(self, config: DetectorConfig | None = None,
                 free_mask: np.ndarray | None = None) -> None:
        self.config = config or DetectorConfig()
        self.free = None
        self._free_u8 = None
        if free_mask is not None:
            free = np.asarray(free_mask, bool)
            # Dark pixels outside the channel (filled walls, posts, the chip's outside)
            # are never robot: they are masked out before the components, so that a
            # cluster touching a dark wall does not merge with it.
            self._free_u8 = free.astype(np.uint8)
            # Tolerate segmentation error at the channel's edge for the centre check.
            self.free = cv2.dilate(self._free_u8, np.ones((7, 7), np.uint8)) > 0

    def _kernels(self) -> tuple[int, int]:
        r = self.config.robot_radius_px
        if r is None:
            return 41, 3
        bg = int(np.clip(2.6 * r, 11, 151)) | 1
        op = int(np.clip(0.3 * r, 3, 9)) | 1
        return bg, op

    def detect(self, gray: np.ndarray, roi: tuple[int, int, int, int] | None = None
               ) -> list[Detection]:
        """All accepted clusters in ``gray`` (2-D uint8), largest first.

        ``roi`` = (x, y, w, h) restricts the search (clipped to the frame); returned
        coordinates are always full-frame.
        """
        h, w = gray.shape[:2]
        x0, y0, x1, y1 = 0, 0, w, h
        if roi is not None:
            rx, ry, rw, rh = (int(round(v)) for v in roi)
            x0, y0 = max(0, rx), max(0, ry)
            x1, y1 = min(w, rx + rw), min(h, ry + rh)
            if x1 - x0 < 3 or y1 - y0 < 3:
                return []
        sub = gray[y0:y1, x0:x1]
        k_bg, k_open = self._kernels()
        cfg = self.config
        bg = cv2.dilate(sub, cv2.getStructuringElement(cv2.MORPH_RECT, (k_bg, k_bg)))
        dark = (sub.astype(np.float32) < cfg.dark_ratio * bg.astype(np.float32)).astype(np.uint8)
        if self._free_u8 is not None and self._free_u8.shape == (h, w):
            dark &= self._free_u8[y0:y1, x0:x1]
        el = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k_open, k_open))
        dark = cv2.morphologyEx(dark, cv2.MORPH_OPEN, el)
        dark = cv2.morphologyEx(dark, cv2.MORPH_CLOSE, el)
        n, _, stats, cents = cv2.connectedComponentsWithStats(dark, connectivity=8)
        out = []
        max_area = cfg.max_area_frac * h * w
        for i in range(1, n):
            bx, by, bw, bh, area = (int(v) for v in stats[i])
            if area < cfg.area_threshold or area > max_area:
                continue
            if area / float(bw * bh) < cfg.min_fill or max(bw, bh) > cfg.max_aspect * min(bw, bh):
                continue
            # Clipped by the search window: its centroid would be biased.
            if roi is not None and ((bx == 0 and x0 > 0) or (by == 0 and y0 > 0)
                                    or (bx + bw == x1 - x0 and x1 < w)
                                    or (by + bh == y1 - y0 and y1 < h)):
                continue
            c = np.array([cents[i][0] + x0, cents[i][1] + y0], np.float64)
            if self.free is not None and self.free.shape == (h, w):
                cx, cy = int(round(c[0])), int(round(c[1]))
                if not self.free[min(max(cy, 0), h - 1), min(max(cx, 0), w - 1)]:
                    continue
            out.append(Detection(c, (bx + x0, by + y0, bw, bh), float(area)))
        out.sort(key=lambda d: -d.area)
        return out

    def detect_cluster(self, gray: np.ndarray, roi: tuple[int, int, int, int] | None = None
                       ) -> Detection | None:
        """The largest accepted cluster, or None (Algorithm 1's detect_cluster)."""
        found = self.detect(gray, roi)
        return found[0] if found else None
