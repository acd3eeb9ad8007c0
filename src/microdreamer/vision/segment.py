"""Segmentation of a chip image into channel (free space) and walls.

Two backends return the same :class:`Segmentation`:

* ``classical`` (works out of the box): the chip's walls show either as thin dark
  outlines on a bright field (PDMS chips in bright field, like the lab's racetrack photo)
  or as filled dark areas. Thresholding alone cannot tell channel from wall in the first
  case (both are bright), so the classical backend finds *barriers* instead:

  1. flatten uneven illumination (a quadratic surface fitted to the bright pixels);
  2. barriers = thin dark structures (black-hat above a noise-relative threshold, with
     hysteresis) plus filled dark walls (cut at half contrast: the midpoint of the two
     Otsu classes' medians on the smoothed, flattened image);
  3. remove an eyepiece crosshair (dark rows/columns spanning the whole image) and
     bridge the outlines it crossed;
  4. repair gaps in outlines *along the outlines only*: barrier pixels with a clear
     local direction (structure tensor) are grouped by direction and each group is
     closed with a short line of its own direction (``2 * line_px + 1`` px). The two
     ends of an interrupted outline join; the two parallel outlines of a channel or of
     a thin wall never do (no point of one lies along the other's direction), so a
     noisy or faint outline no longer lets the channel leak into the walls/outside;
  5. enclosed regions = 4-connected components of the non-barrier pixels (an image
     with almost no barrier pixels, e.g. sensor noise, has no channel structure: an
     error says so, as it does when the channel would cover the whole image);
  6. choose which regions are channel: those containing the point prompts, or, with no
     prompt, the no-prompt rule (:func:`_rule_region`). Candidates are the *enclosed*
     regions: those meeting the field's edge along less than ``port_frac`` (10%) of its
     length (the outside of a chip meets it widely, a channel at most through its narrow
     inlets). The field's edge is the image border or, in a full camera frame, the rim
     of the eyepiece's round field of view (a bright disk in a dark surround that
     reaches the image border, :func:`_field_of_view`), so the field around the chip is
     outside too. One candidate is the channel; none: the largest region. Of several,
     each scores ``area x min(1, thinness / THIN)^2 x (1 + 0.5 x min(ports, 2))``:
     thinness = area / r^2 with r the region's typical half-width (90th percentile of
     its pixels' distance to the nearest wall, debris specks ignored), 40 (``THIN``)
     and more for a network of narrow channels, 7-15 for a chamber, a glass edge or a
     patch of the field; ports = its narrow contacts with the field's edge. The best
     wins when it scores at least ``MARGIN`` (2) times the next; otherwise
     :class:`AmbiguousChannelError` lists the close candidates (centroid, area, why, a
     point inside each) and asks for a point prompt;
  7. barrier pixels go to their nearest region; near the half-way line between the
     channel and another region the outline's centre decides (a pixel is channel while
     the image brightens from it toward the channel), so an outline is split at its
     centre line; into a filled wall the channel grows up to the wall's half-contrast
     edge, elsewhere at most ``max_extend_px``. Debris inside the channel is filled
     (holes that hold no other region), and a morphological closing cleans the result;
  8. inlet/outlet ports that run off the field's edge (the image border or the field
     of view's rim) and are narrower than half the channel's widest width are cut off at
     their neck (the chip's body is the working area, as in the lab's segmentation); a
     channel inside the field is unchanged.

* ``sam``: Segment Anything (``pip install 'microdreamer[sam]'`` and a checkpoint
  file) with point prompts; without prompts the deepest point of the classical
  segmentation is used. The mask is cleaned by the same closing and hole filling.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage as ndi

from microdreamer.layouts import Layout


class SegmentationError(ValueError):
    """An image, prompt or SAM checkpoint that cannot be segmented, with the fix."""


@dataclass
class Segmentation:
    """Result of segmenting a chip image.

    Attributes:
        mask: bool (H, W) at the image's size, True in free channel space.
        backend: ``"classical"`` or ``"sam"``.
        points: the point prompts used, (N, 2) x, y in image px.
        barrier: bool (H, W) pixels found as outline/wall (classical backend).
        labels: int (H, W) enclosed-region labels (classical backend; 0 = barrier).
        selected: labels chosen as channel.
    """

    mask: np.ndarray
    backend: str
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    barrier: np.ndarray | None = None
    labels: np.ndarray | None = None
    selected: tuple[int, ...] = ()

    def to_layout(self, um_per_px: float = 1.0, name: str = "segmented",
                  n_points: int = 64, seed: int = 0) -> Layout:
        """The segmented chip as a :class:`Layout` at the image's resolution.

        Starts and targets are ``n_points`` points spread over the largest free region
        (kept away from walls by a quarter of the region's maximal clearance).
        """
        if not self.mask.any():
            raise SegmentationError("segmentation found no free channel: give a --point "
                                    "inside the channel or check the photo")
        labels, n = ndi.label(self.mask)
        sizes = np.bincount(labels.ravel(), minlength=n + 1)
        sizes[0] = 0
        region = labels == int(sizes.argmax())
        clear = ndi.distance_transform_edt(region)
        ok = clear >= 0.25 * clear.max()
        ys, xs = np.nonzero(ok)
        rng = np.random.default_rng(seed)
        pick = rng.choice(len(xs), size=min(n_points, len(xs)), replace=False)
        pts = np.stack([xs[pick], ys[pick]], axis=1).astype(np.float32)
        return Layout(self.mask, um_per_px, starts=pts, targets=pts, name=name)


# ====================================================================== helpers


def to_gray(image: np.ndarray, what: str = "image") -> np.ndarray:
    """A 2-D uint8 grey copy of an image (grey, BGR, BGRA, bool or float in [0, 1])."""
    if image is None:
        raise SegmentationError(f"{what} is None (unreadable file?)")
    img = np.asarray(image)
    if img.size == 0 or img.ndim not in (2, 3):
        raise SegmentationError(f"{what} must be an (H, W) or (H, W, 3) image, got shape "
                                f"{img.shape}")
    if img.ndim == 3:
        if img.shape[2] == 1:
            img = img[..., 0]
        elif img.shape[2] in (3, 4):
            img = cv2.cvtColor(np.ascontiguousarray(img[..., :3]).astype(np.uint8)
                               if img.dtype != np.uint8 else np.ascontiguousarray(img[..., :3]),
                               cv2.COLOR_BGR2GRAY)
        else:
            raise SegmentationError(f"{what} has {img.shape[2]} channels; use grey or BGR")
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    elif img.dtype != np.uint8:
        f = img.astype(np.float64)
        if f.max() <= 1.0:
            f = f * 255.0
        img = np.clip(f, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(img)


def _ellipse(d: int) -> np.ndarray:
    d = max(1, int(d) | 1)
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (d, d))


def illumination(gray: np.ndarray, iterations: int = 2) -> np.ndarray:
    """Smooth illumination (float32 (H, W)): quadratic surface fitted to bright pixels."""
    h, w = gray.shape
    step = max(1, min(h, w) // 128)
    sub = gray[::step, ::step].astype(np.float64)
    ys, xs = np.mgrid[0:h:step, 0:w:step].astype(np.float64)
    xs, ys = xs / w - 0.5, ys / h - 0.5
    basis = np.stack([np.ones_like(xs), xs, ys, xs * xs, xs * ys, ys * ys], axis=-1)
    # Start from the bright end: the field may cover less than half the image (filled
    # walls around a narrow channel).
    fit = np.full_like(sub, np.percentile(sub, 95))
    for _ in range(iterations):
        norm = sub / np.maximum(fit, 1.0)
        thr, _ = cv2.threshold(np.clip(norm * 128, 0, 255).astype(np.uint8), 0, 255,
                               cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        bright = norm * 128 > max(thr, 0.8 * 128)
        if bright.sum() < 12:
            break
        coef, *_ = np.linalg.lstsq(basis[bright], sub[bright], rcond=None)
        # Clamp to the range seen on the bright pixels: a quadratic fitted to a narrow
        # channel band must not extrapolate wildly over the walls around it.
        lo, hi = (float(v) for v in np.percentile(sub[bright], [1, 99.5]))
        lo, hi = 0.7 * lo, 1.1 * hi  # loose: keep real vignetting, stop runaway fits
        fit = np.clip(basis @ coef, lo, hi)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    xx, yy = xx / w - 0.5, yy / h - 0.5
    if fit.shape == sub.shape and np.allclose(fit, fit.flat[0]):
        return np.full((h, w), max(float(fit.flat[0]), 1.0), np.float32)
    full = (coef[0] + coef[1] * xx + coef[2] * yy + coef[3] * xx * xx + coef[4] * xx * yy
            + coef[5] * yy * yy)
    return np.clip(full, max(lo, 1.0), max(hi, 1.0)).astype(np.float32)


def noise_sigma(gray: np.ndarray) -> float:
    """Robust estimate of the pixel noise (grey levels): MAD of a high-pass image."""
    g = gray.astype(np.float32)
    d = g - cv2.GaussianBlur(g, (0, 0), 1.5)
    return float(1.4826 * np.median(np.abs(d - np.median(d)))) + 1e-3


def _remove_crosshair(lines: np.ndarray, frac: float = 0.75, max_px: int = 7) -> np.ndarray:
    """Erase an eyepiece crosshair overlay: a thin dark row AND a thin dark column that
    both cover ``frac`` of the image and run out to both image edges. A real wall
    rarely does both.

    The outlines it crossed are bridged by copying the line state from just outside
    the erased band when both sides agree.
    """
    bands = []
    for axis in (0, 1):
        a = lines if axis == 0 else lines.T  # rows of ``a``: image rows, then columns
        cover = a.mean(axis=1)
        m = max(2, a.shape[1] // 30)
        # It runs to both image edges (walls inside the field of view do not).
        ends = np.minimum(a[:, :m].mean(axis=1), a[:, -m:].mean(axis=1))
        band = (cover > frac) & (ends > 0.5)
        if not band.any():
            return lines
        # Include the soft shoulders of the crosshair line.
        band |= ndi.binary_dilation(band, iterations=2) & (cover > 0.3)
        runs = [r for r in _runs(band) if r[1] - r[0] <= max_px]
        if not runs:
            return lines
        bands.append(runs)
    out = lines.copy()
    for axis, runs in enumerate(bands):
        a = out if axis == 0 else out.T
        for lo, hi in runs:
            if lo > 0 and hi < a.shape[0]:
                a[lo:hi] = (a[lo - 1] & a[hi])[None, :]
            else:
                a[lo:hi] = False
    return out


def _hysteresis(weak: np.ndarray, strong: np.ndarray) -> np.ndarray:
    n, lab = cv2.connectedComponents(weak.astype(np.uint8), connectivity=8)
    keep = np.zeros(n, bool)
    keep[np.unique(lab[strong & weak])] = True
    keep[0] = False
    return keep[lab]


def _runs(flags: np.ndarray) -> list[tuple[int, int]]:
    idx = np.flatnonzero(np.diff(np.concatenate([[0], flags.astype(np.int8), [0]])))
    return [(int(idx[i]), int(idx[i + 1])) for i in range(0, len(idx), 2)]


# ====================================================================== classical


def find_barriers(gray: np.ndarray, line_px: float = 4.0, k_sigma: float = 6.0,
                  crosshair: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Bool (H, W) maps of barrier pixels (outlines and walls) and of thick dark walls.

    ``line_px`` is the widest outline expected (px): black-hat with a disk a few times
    wider picks them; ``k_sigma`` sets the threshold in units of the noise. The second
    map holds the dark areas too thick to be outlines or debris (filled walls, posts).
    """
    maps = _barrier_maps(gray, line_px, k_sigma, crosshair)
    return maps.lines, maps.thick


@dataclass
class _Barriers:
    lines: np.ndarray  # all barrier pixels (outlines, filled walls, debris)
    walls: np.ndarray  # filled dark walls, cut at half contrast (empty for outline chips)
    thick: np.ndarray  # the part of ``walls`` too thick to be an outline or debris
    smooth: np.ndarray  # flattened, lightly smoothed image (field at ~200)


def _barrier_maps(gray: np.ndarray, line_px: float, k_sigma: float,
                  crosshair: bool) -> _Barriers:
    g = gray.astype(np.float32)
    illum = illumination(gray)
    flat = g / illum * 200.0  # bright field at ~200 whatever the lighting
    # A light smoothing keeps 2-px outlines but cuts the noise ~3x.
    smooth = cv2.GaussianBlur(flat, (0, 0), 1.0)
    k = _ellipse(int(round(3 * line_px)) + 2)
    bh = cv2.morphologyEx(smooth, cv2.MORPH_CLOSE, k) - smooth
    # Robust noise-relative threshold from the black-hat's own background statistics
    # (outlines are a small fraction of the pixels), never below 4% of the field.
    sub = bh[::2, ::2]
    med = float(np.median(sub))
    mad = 1.4826 * float(np.median(np.abs(sub - med)))
    thr = max(med + k_sigma * mad, 8.0)
    # Hysteresis: weaker pixels join when connected to strong ones, which keeps faint,
    # noisy outlines continuous without picking up isolated noise.
    lines = _hysteresis(bh > 0.5 * thr, bh > thr)
    # Large dark areas (filled walls): dark on the flattened image and thick.
    dark = flat < 0.5 * (200.0 + np.percentile(flat, 1))
    thick = cv2.morphologyEx(dark.astype(np.uint8), cv2.MORPH_OPEN, k) > 0
    walls = np.zeros_like(thick)
    thick_walls = walls
    if thick.mean() > 0.02:
        # The wall's edge is where the (blurred) step is half-way between the wall and
        # the field levels: the midpoint of the two Otsu classes' medians.
        img8 = np.clip(smooth, 0, 255).astype(np.uint8)
        otsu, _ = cv2.threshold(img8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        lo, hi = smooth[img8 <= otsu], smooth[img8 > otsu]
        mid = 0.5 * (float(np.median(lo)) + float(np.median(hi))) if lo.size and hi.size \
            else float(otsu)
        walls = smooth < mid
        walls = cv2.morphologyEx(walls.astype(np.uint8), cv2.MORPH_OPEN, _ellipse(3)) > 0
        lines |= walls
        thick_walls = cv2.morphologyEx(walls.astype(np.uint8), cv2.MORPH_OPEN, k) > 0
    if crosshair:
        lines = _remove_crosshair(lines)
    # Bridge one-pixel gaps in faint outlines, then longer gaps along each outline's
    # own direction (never across a channel).
    lines = cv2.morphologyEx(lines.astype(np.uint8), cv2.MORPH_CLOSE, _ellipse(3)) > 0
    angle, coherence = line_orientation(smooth)
    lines = bridge_gaps(lines, angle, coherence, int(round(2 * line_px)) + 1)
    return _Barriers(lines, walls, thick_walls, smooth)


def _line_kernel(length: int, angle: float) -> np.ndarray:
    """A 1-px digital line of ``length`` (odd) px through the centre at ``angle`` (rad)."""
    k = np.zeros((length, length), np.uint8)
    c = length // 2
    dx, dy = c * np.cos(angle), c * np.sin(angle)
    cv2.line(k, (int(round(c - dx)), int(round(c - dy))),
             (int(round(c + dx)), int(round(c + dy))), 1, 1)
    return k


def line_orientation(image: np.ndarray, sigma: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Local line direction (rad in [0, pi), along the structure) and its coherence
    (0 = no direction, 1 = a clean straight edge or line) from the structure tensor of
    ``image`` integrated over a Gaussian of ``sigma`` px."""
    g = image.astype(np.float32)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    jxx = cv2.GaussianBlur(gx * gx, (0, 0), sigma)
    jyy = cv2.GaussianBlur(gy * gy, (0, 0), sigma)
    jxy = cv2.GaussianBlur(gx * gy, (0, 0), sigma)
    # Gradient direction is 0.5 atan2(2 Jxy, Jxx - Jyy); the line runs across it.
    angle = (0.5 * np.arctan2(2 * jxy, jxx - jyy) + np.pi / 2) % np.pi
    coherence = np.sqrt((jxx - jyy) ** 2 + 4 * jxy ** 2) / (jxx + jyy + 1e-6)
    return angle, coherence


def bridge_gaps(lines: np.ndarray, angle: np.ndarray, coherence: np.ndarray,
                length: int = 9, n_angles: int = 16, min_coherence: float = 0.5,
                min_px: int | None = None) -> np.ndarray:
    """Close gaps shorter than ``length`` px in outlines, only *along* the outlines.

    ``angle`` and ``coherence`` give each pixel's local line direction (see
    :func:`line_orientation`). Barrier pixels with a clear direction (coherence at
    least ``min_coherence``) that belong to outline pieces of at least ``min_px`` px are
    grouped by direction (``n_angles`` bins); each group is closed with a straight
    line of ``length`` px of its own direction. So the two ends of an interrupted
    outline join, while the two outlines of a channel or of a thin wall (parallel,
    side by side) never do, nor do debris specks (small, no direction).
    """
    length = max(3, int(length) | 1)
    if min_px is None:
        min_px = 2 * length
    n, lab, stats, _ = cv2.connectedComponentsWithStats(lines.astype(np.uint8),
                                                        connectivity=8)
    big = stats[:, cv2.CC_STAT_AREA] >= min_px
    big[0] = False
    oriented = big[lab] & (coherence >= min_coherence)
    if not oriented.any():
        return lines
    bins = np.round(angle / np.pi * n_angles).astype(np.int32) % n_angles
    out = lines.copy()
    for i in range(n_angles):
        sel = oriented & (bins == i)
        if sel.sum() >= 2:
            k = _line_kernel(length, i * np.pi / n_angles)
            out |= cv2.morphologyEx(sel.astype(np.uint8), cv2.MORPH_CLOSE, k) > 0
    return out


def segment_classical(image: np.ndarray, points: np.ndarray | None = None, *,
                      line_px: float = 4.0, min_region_frac: float = 2e-4,
                      port_frac: float = 0.1, max_extend_px: float = 1.5,
                      closing_px: int = 3, crosshair: bool = True,
                      cut_ports: bool = True) -> Segmentation:
    """Segment a chip image with the classical backend (see the module docstring).

    Args:
        image: grey or BGR image.
        points: optional (N, 2) x, y image px inside the channel: the regions holding
            them are channel.
        line_px: widest outline expected, px.
        min_region_frac: regions smaller than this fraction of the image are debris.
        port_frac: a region meeting the field's edge (the image border, or the rim of
            the field of view in a full camera frame) along less than this fraction of
            its length counts as enclosed (the no-prompt rule).
        max_extend_px: how far the channel may grow into a thick wall beside it.
        closing_px: final morphological closing (the paper's cleaning step); 0 = none.
        crosshair: remove an eyepiece crosshair overlay.
        cut_ports: cut off inlet/outlet ports that run off the field's edge (see
            :func:`_cut_ports`).

    Raises:
        SegmentationError: an image with no channel structure, a bad prompt;
            :class:`AmbiguousChannelError` (a subclass) when, with no prompt, several
            regions could be the channel: it lists them (``.candidates``).
    """
    gray = to_gray(image)
    h, w = gray.shape
    if h < 8 or w < 8:
        raise SegmentationError(f"image is {w}x{h} px: too small to segment (>= 8x8)")
    if int(gray.max()) - int(gray.min()) < 10:
        raise SegmentationError("image is blank (no contrast): check exposure and focus")
    maps = _barrier_maps(gray, line_px, 6.0, crosshair)
    barrier, thick = maps.lines, maps.thick
    if barrier.mean() < MIN_BARRIER_FRAC:
        raise SegmentationError(_no_structure(f"wall or outline pixels: {barrier.mean():.3%} "
                                              "of the image"))
    n, labels, stats, centroids = cv2.connectedComponentsWithStats(
        (~barrier).astype(np.uint8), connectivity=4)
    areas = stats[:, cv2.CC_STAT_AREA].copy()
    areas[0] = 0
    # Label 0 of connectedComponents is the barrier (its input was 0 there).
    min_area = max(16, int(min_region_frac * h * w))
    big = np.nonzero(areas >= min_area)[0]
    if len(big) == 0:
        raise SegmentationError("no enclosed region found: the image may be out of focus "
                                "or all wall; check the photo or use the SAM backend")
    # The field's edge: the image border, or the rim of the eyepiece's field of view
    # when the frame shows its dark surround (a full camera frame).
    edge = _field_edge(_field_of_view(thick), 4 * line_px, (h, w))
    pts = _points(points, w, h)
    if len(pts):
        selected = _regions_at(pts, labels, set(big.tolist()))
    else:
        selected = [_rule_region(labels, stats, centroids, big, port_frac, barrier, edge,
                                 line_px)]
    sel = np.isin(labels, selected)
    other = np.isin(labels, [b for b in big if b not in selected])
    # Every non-region pixel (outline, debris, tiny region) joins its nearest region;
    # near the half-way line between the channel and another region, the outline's
    # centre decides instead (a pixel joins the channel while the image still darkens
    # from it away from the channel: it lies on the channel's side of the line).
    d_sel, (iy, ix) = ndi.distance_transform_edt(~sel, return_indices=True)
    d_other = ndi.distance_transform_edt(~other)
    reach = _reach(d_other, maps.walls, max_extend_px, line_px)
    gy, gx = np.gradient(maps.smooth)
    yy, xx = np.indices(sel.shape)
    toward = gx * (ix - xx) + gy * (iy - yy) > 0  # brighter toward the channel
    margin = _SPLIT_MARGIN_PX
    join = (d_sel + margin < d_other) | ((np.abs(d_sel - d_other) <= margin) & toward)
    # Filled walls are walls: the channel stops at their edge (half contrast).
    mask = sel | (join & (d_sel <= reach) & ~maps.walls)
    mask = _fill_holes(mask, other | thick)
    if closing_px > 1:
        mask = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE,
                                _ellipse(closing_px)) > 0
        mask &= ~other | sel
    if cut_ports:
        mask = _cut_ports(mask, pts, edge=edge)
    if mask.mean() > MAX_CHANNEL_FRAC:
        raise SegmentationError(_no_structure(f"the channel would be {mask.mean():.1%} of "
                                              "the image"))
    return Segmentation(mask, "classical", pts, barrier, labels,
                        tuple(int(s) for s in selected))


_SPLIT_MARGIN_PX = 1.5

#: Below this fraction of wall/outline pixels an image has no channel structure (noise,
#: an empty field of view). Measured: the synthetic chips of benchmarks/segmentation.py
#: (every layout and style, 640x480) 3.6-18%, the lab's chip images 8-82%, uniform or
#: Gaussian sensor noise (8 and 16 bit) exactly 0.
MIN_BARRIER_FRAC = 5e-4
#: A "channel" covering more of the image than this is no channel: nothing bounds it.
MAX_CHANNEL_FRAC = 0.995


def _no_structure(detail: str) -> str:
    return (f"no channel structure found ({detail}): the image shows no walls or channel "
            "outlines (noise, an empty field of view, far out of focus?); check the photo: "
            "a bright-field image of the chip")


def _reach(d_other: np.ndarray, walls: np.ndarray, max_extend_px: float,
           line_px: float) -> np.ndarray:
    """Per-pixel reach (px) of the channel into barrier pixels.

    Where another region faces the channel across a thin outline (``d_other``: distance
    to it), unlimited: the split rule then cuts the outline at its centre. Beside a
    filled wall, up to ``line_px``: the wall's half-contrast edge stops the channel
    (the black-hat also marks the blurred rim in front of it). Elsewhere (an outline
    with nothing beyond, the chip's edge) at most ``max_extend_px``.
    """
    thin = d_other <= 2 * max(max_extend_px, 1.0) + 6
    reach = np.full(d_other.shape, float(max_extend_px), np.float32)
    if walls.any():
        near_wall = ndi.distance_transform_edt(~walls) <= line_px
        reach[near_wall] = max(float(max_extend_px), float(line_px))
    reach[thin] = np.inf
    return reach


def _cut_ports(mask: np.ndarray, pts: np.ndarray, frac: float = 0.5,
               edge: np.ndarray | None = None) -> np.ndarray:
    """Cut off the inlet/outlet ports: channel parts that reach the field's edge (the
    image border, or ``edge``: see :func:`_field_edge`) and are narrower than ``frac``
    of the channel's widest width (they lie outside the opening of the mask by a disk
    of radius ``frac`` x its maximal clearance). The chip's working area is its body, as
    in the lab's own segmentation; a port holding a point prompt is kept. A channel that
    does not reach the edge is unchanged."""
    if edge is None:
        edge = _field_edge(None, 0, mask.shape)
    if not (mask & edge).any():
        return mask
    clear = ndi.distance_transform_edt(mask)
    r = frac * float(clear.max())
    if r < 2:
        return mask
    body = ndi.distance_transform_edt(~(clear > r)) <= r
    n, lab = cv2.connectedComponents((mask & ~body).astype(np.uint8), connectivity=8)
    if n <= 1:
        return mask
    cut = np.zeros(n, bool)
    cut[np.unique(lab[edge])] = True
    cut[0] = False
    for x, y in pts:
        cut[lab[int(round(y)), int(round(x))]] = False
    return mask & ~cut[lab]


def _fill_holes(mask: np.ndarray, other: np.ndarray) -> np.ndarray:
    """Fill holes of ``mask`` that hold no pixel of another region (debris, specks)."""
    n, lab = cv2.connectedComponents((~mask).astype(np.uint8), connectivity=4)
    if n <= 1:
        return mask
    h, w = mask.shape
    has_other = np.bincount(lab[other], minlength=n) > 0
    border = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    fill = ~has_other
    fill[0] = False
    fill[border] = False
    return mask | fill[lab]


def _points(points, w: int, h: int) -> np.ndarray:
    if points is None:
        return np.zeros((0, 2), np.float32)
    pts = np.asarray(points, np.float32).reshape(-1, 2)
    for x, y in pts:
        if not (0 <= x < w and 0 <= y < h):
            raise SegmentationError(f"point ({x:g}, {y:g}) lies outside the {w}x{h} image")
    return pts


def _regions_at(pts: np.ndarray, labels: np.ndarray, big: set[int]) -> list[int]:
    """Regions holding the points; a point on an outline takes the nearest big region."""
    bigmask = np.isin(labels, list(big))
    _, (iy, ix) = ndi.distance_transform_edt(~bigmask, return_indices=True)
    out = []
    for x, y in pts:
        xi, yi = int(round(x)), int(round(y))
        lab = int(labels[iy[yi, xi], ix[yi, xi]])
        if lab not in out:
            out.append(lab)
    return out


# ---------------------------------------------------------------------- no-prompt rule

#: A candidate at least this thin (area / r^2, r its half-width: see ChannelCandidate)
#: is a channel network and counts its whole area; a more compact one (a chamber, a glass
#: edge, a patch of the field: a square gives ~8.5, a disk ~6.7, a 2:1 rectangle ~15) is
#: discounted by (thinness / THIN)^2. Measured: the chips' channels 44-175 (synthetic,
#: 1920x1080 frames) and 61 (the lab's racetrack photo); the rectangle below the chip in
#: the synthetic full frame 11, the racetrack's island 8-25.
THIN = 40.0
#: The no-prompt rule takes the best candidate only when it scores at least MARGIN times
#: the next one; otherwise it stops with :class:`AmbiguousChannelError`.
MARGIN = 2.0


@dataclass(frozen=True)
class ChannelCandidate:
    """An enclosed region the no-prompt rule scored as a possible channel (image px).

    Attributes:
        label: its label in :attr:`Segmentation.labels` / :attr:`AmbiguousChannelError.labels`.
        area: pixels.
        centroid: (x, y) of its pixels (for a ring it lies in the hole).
        point: (x, y) of its deepest pixel: a point prompt that selects it.
        half_width: r, the 90th percentile of its pixels' distance to the nearest wall
            (debris specks ignored): its typical half-width, robust to one wide spot.
        thinness: area / r^2 (a disk ~6.7, a channel network 40 and more).
        ports: narrow contacts with the field's edge (inlets/outlets).
        score: area x min(1, thinness / THIN)^2 x (1 + 0.5 x min(ports, 2)).
    """

    label: int
    area: int
    centroid: tuple[float, float]
    point: tuple[int, int]
    half_width: float
    thinness: float
    ports: int
    score: float

    @property
    def why(self) -> str:
        """Why it is a candidate, in words."""
        shape = "thin, channel-like" if self.thinness >= THIN else "compact"
        ports = {0: "no port", 1: "1 port"}.get(self.ports, f"{self.ports} ports")
        return f"{shape} (area/r^2 {self.thinness:.0f}, half-width {self.half_width:.0f} px), " \
               f"{ports}"


class AmbiguousChannelError(SegmentationError):
    """Several regions could be the channel: the no-prompt rule stops and asks for a point.

    Attributes:
        candidates: the close candidates, best first.
        labels: int (H, W) region labels the candidates refer to.
    """

    def __init__(self, candidates: list[ChannelCandidate], labels: np.ndarray) -> None:
        self.candidates = candidates
        self.labels = labels
        listing = "; ".join(
            f"#{i} centroid ({c.centroid[0]:.0f}, {c.centroid[1]:.0f}), {c.area} px, {c.why}, "
            f"select it with --point {c.point[0]},{c.point[1]}"
            for i, c in enumerate(candidates, 1))
        super().__init__(f"{len(candidates)} regions could be the channel (scores within "
                         f"{MARGIN:g}x of each other): {listing}. Give --point X,Y inside "
                         "the channel")


def _field_of_view(thick: np.ndarray, min_dark: float = 0.05,
                   tol: float = 0.02) -> np.ndarray | None:
    """The eyepiece's round field of view when the frame shows it, else None.

    A full camera frame shows a bright disk (which the image border may clip) in a dark
    surround: the thick dark area connected to the image border. What that area leaves
    (its largest piece, holes filled) is the field of view when its rim is a circle: a
    circle fitted to the rim (its outline off the image border, at least half the
    circumference) stays within ``tol`` x radius of it (median), and it fills 90% of the
    disk within the image. A filled-wall chip's walls reach the border too, but what
    they leave (a channel network, a maze's square) has no round rim.
    """
    if thick.mean() < min_dark:
        return None
    h, w = thick.shape
    n, lab = cv2.connectedComponents(thick.astype(np.uint8), connectivity=8)
    border = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    dark = np.isin(lab, border[border > 0])
    if dark.mean() < min_dark:
        return None
    contours, _ = cv2.findContours((~dark).astype(np.uint8), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    c = max(contours, key=cv2.contourArea)
    p = c[:, 0, :].astype(np.float64)
    rim = p[(p[:, 0] > 1) & (p[:, 1] > 1) & (p[:, 0] < w - 2) & (p[:, 1] < h - 2)]
    if len(rim) < 50:
        return None
    # Algebraic circle fit: x^2 + y^2 + D x + E y + F = 0.
    a = np.stack([rim[:, 0], rim[:, 1], np.ones(len(rim))], axis=1)
    (d, e, f), *_ = np.linalg.lstsq(a, -(rim ** 2).sum(axis=1), rcond=None)
    cx, cy = -d / 2, -e / 2
    r2 = cx * cx + cy * cy - f
    if r2 <= 0:
        return None
    r = float(np.sqrt(r2))
    off = np.abs(np.hypot(rim[:, 0] - cx, rim[:, 1] - cy) - r)
    if len(rim) < np.pi * r or np.median(off) > tol * r:
        return None
    inside = np.zeros((h, w), np.uint8)
    cv2.drawContours(inside, [c], -1, 1, -1)
    disk = np.zeros_like(inside)
    cv2.circle(disk, (int(round(cx)), int(round(cy))), int(round(r)), 1, -1)
    if inside.sum() < 0.9 * disk.sum():
        return None
    return inside > 0


def _field_edge(fov: np.ndarray | None, inset: float, shape: tuple[int, int]) -> np.ndarray:
    """Bool (H, W) line of the field's edge: the image border, or, with a field of view
    (:func:`_field_of_view`), its rim ``inset`` px inside (past the rim's own shading,
    where the regions begin) and the image border where the field reaches it."""
    edge = np.zeros(shape, bool)
    edge[[0, -1], :] = True
    edge[:, [0, -1]] = True
    if fov is None:
        return edge
    inner = cv2.erode(fov.astype(np.uint8), _ellipse(2 * int(round(inset)) + 1),
                      borderType=cv2.BORDER_CONSTANT, borderValue=0)
    core = cv2.erode(inner, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT,
                     borderValue=0)
    return ((inner > 0) & (core == 0)) | (edge & fov)


def channel_candidates(labels: np.ndarray, stats: np.ndarray, centroids: np.ndarray,
                       regions: list[int], barrier: np.ndarray, edge: np.ndarray,
                       speck_px: float) -> list[ChannelCandidate]:
    """Score ``regions`` as possible channels (see :class:`ChannelCandidate`), best first.

    Barrier pieces spanning less than ``speck_px`` (debris) are ignored when measuring
    the half-width: a speck inside a chamber must not make it look thin.
    """
    n, blab, bst, _ = cv2.connectedComponentsWithStats(barrier.astype(np.uint8),
                                                       connectivity=8)
    speck = np.maximum(bst[:, cv2.CC_STAT_WIDTH], bst[:, cv2.CC_STAT_HEIGHT]) < speck_px
    speck[0] = False
    walls = barrier & ~speck[blab]
    clear = cv2.distanceTransform((~walls).astype(np.uint8), cv2.DIST_L2,
                                  cv2.DIST_MASK_PRECISE)
    out = []
    for lab in regions:
        x, y, bw, bh, area = (int(v) for v in stats[lab])
        sl = (slice(y, y + bh), slice(x, x + bw))
        region = labels[sl] == lab
        d = np.where(region, clear[sl], -1.0)
        r = max(float(np.percentile(d[region], 90)), 1.0)
        thin = area / r ** 2
        ports = cv2.connectedComponents((edge[sl] & region).astype(np.uint8),
                                        connectivity=8)[0] - 1
        iy, ix = np.unravel_index(int(np.argmax(d)), d.shape)
        score = area * min(1.0, thin / THIN) ** 2 * (1.0 + 0.5 * min(ports, 2))
        out.append(ChannelCandidate(int(lab), area, (float(centroids[lab][0]),
                                                     float(centroids[lab][1])),
                                    (x + int(ix), y + int(iy)), r, thin, int(ports), score))
    return sorted(out, key=lambda c: -c.score)


def _rule_region(labels: np.ndarray, stats: np.ndarray, centroids: np.ndarray,
                 big: np.ndarray, port_frac: float, barrier: np.ndarray, edge: np.ndarray,
                 line_px: float) -> int:
    """The documented no-prompt rule (see the module docstring, step 6).

    Candidates are the *enclosed* regions: those meeting the field's edge (``edge``: the
    image border or the field of view's rim) along less than ``port_frac`` of its length
    (a chip's outside, or the field around a chip, meets it widely; a channel at most
    through its narrow ports). One candidate is the channel; if none, the largest
    region. Among several, the channel-like one wins (:func:`channel_candidates`: thin
    networks over compact areas, ports as a bonus) when it scores ``MARGIN`` times the
    next; otherwise :class:`AmbiguousChannelError` lists the close ones.
    """
    contact = np.bincount(labels[edge], minlength=len(stats))
    enclosed = [int(b) for b in big if contact[b] < port_frac * edge.sum()]
    if not enclosed:
        return int(big[np.argmax(stats[big, cv2.CC_STAT_AREA])])
    if len(enclosed) == 1:
        return enclosed[0]
    cands = channel_candidates(labels, stats, centroids, enclosed, barrier, edge,
                               6 * line_px)
    close = [c for c in cands if c.score * MARGIN >= cands[0].score]
    if len(close) > 1:
        raise AmbiguousChannelError(close, labels)
    return cands[0].label


# ====================================================================== SAM


_SAM_TYPES = ("vit_h", "vit_l", "vit_b")


def segment_sam(image: np.ndarray, checkpoint: str | Path, points: np.ndarray | None = None,
                model_type: str | None = None, device: str = "cpu",
                closing_px: int = 5) -> Segmentation:
    """Segment with Segment Anything and point prompts (label 1 = channel).

    ``model_type`` (vit_h / vit_l / vit_b) is guessed from the checkpoint's file name
    when omitted. Without prompts, the deepest point of the classical segmentation is
    the prompt. Raises :class:`SegmentationError` when ``segment-anything`` is not
    installed or the checkpoint is missing, or does not match the model type.
    """
    try:
        from segment_anything import SamPredictor, sam_model_registry
    except ImportError as e:  # optional extra
        raise SegmentationError(
            "the SAM backend needs the 'segment-anything' package: pip install "
            "'microdreamer[sam]' (it pulls torchvision), or use --backend classical") from e
    path = Path(checkpoint)
    if not path.is_file():
        raise SegmentationError(f"SAM checkpoint '{path}' does not exist: download one of "
                                "sam_vit_h_4b8939.pth / sam_vit_l_0b3195.pth / "
                                "sam_vit_b_01ec64.pth from the segment-anything release")
    if model_type is None:
        model_type = next((t for t in _SAM_TYPES if t in path.name.lower()), "vit_h")
    if model_type not in sam_model_registry:
        raise SegmentationError(f"unknown SAM model type '{model_type}': use one of "
                                f"{sorted(sam_model_registry)}")
    gray = to_gray(image)
    h, w = gray.shape
    pts = _points(points, w, h)
    if len(pts) == 0:
        cls = segment_classical(gray)
        dist = ndi.distance_transform_edt(cls.mask)
        y, x = np.unravel_index(int(dist.argmax()), dist.shape)
        pts = np.array([[x, y]], np.float32)
    try:
        sam = sam_model_registry[model_type](checkpoint=str(path))
    except Exception as e:  # a truncated, foreign or mismatched file
        raise SegmentationError(f"cannot load SAM checkpoint '{path}' as model type "
                                f"'{model_type}': {e}. Check the file and --sam-model") from e
    sam.to(device=device)
    predictor = SamPredictor(sam)
    rgb = cv2.cvtColor(gray, cv2.COLOR_GRAY2RGB) if np.asarray(image).ndim == 2 else \
        cv2.cvtColor(np.ascontiguousarray(np.asarray(image)[..., :3]), cv2.COLOR_BGR2RGB)
    predictor.set_image(rgb)
    masks, scores, _ = predictor.predict(point_coords=pts.astype(np.float32),
                                         point_labels=np.ones(len(pts), np.int32),
                                         multimask_output=True)
    mask = np.asarray(masks[int(np.argmax(scores))], bool)
    if closing_px > 1:
        mask = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE,
                                _ellipse(closing_px)) > 0
    # Fill debris-sized holes only: an island (the racetrack's centre) is a wall.
    mask = _fill_small_holes(mask, max(16, int(1e-3 * h * w)))
    return Segmentation(mask, "sam", pts)


def _fill_small_holes(mask: np.ndarray, max_area: int) -> np.ndarray:
    n, lab, stats, _ = cv2.connectedComponentsWithStats((~mask).astype(np.uint8),
                                                        connectivity=4)
    small = stats[:, cv2.CC_STAT_AREA] <= max_area
    small[0] = False
    return mask | small[lab]


def segment(image: np.ndarray, points: np.ndarray | None = None, backend: str = "classical",
            checkpoint: str | Path | None = None, **kw) -> Segmentation:
    """Segment a chip image with ``backend`` ``"classical"`` or ``"sam"``."""
    if backend == "classical":
        return segment_classical(image, points, **kw)
    if backend == "sam":
        if checkpoint is None:
            raise SegmentationError("the SAM backend needs a checkpoint path (--checkpoint)")
        return segment_sam(image, checkpoint, points, **kw)
    raise SegmentationError(f"unknown segmentation backend '{backend}': use classical or sam")


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two bool masks of the same shape."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    if a.shape != b.shape:
        raise ValueError(f"masks differ in shape: {a.shape} vs {b.shape}")
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0
