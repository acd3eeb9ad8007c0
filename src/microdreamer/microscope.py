"""Microscope-like frames of a chip with a bubble-cluster microrobot, with ground truth.

The simulator's stand-in for the bench camera: it draws what the inverted bright-field
microscope shows (a bright field, the channel walls as thin dark outlines like the lab's
racetrack photo, or as filled dark walls; a dark bubble cluster with soft edges and
internal texture; debris, fibres and small stray bubbles as distractors; Gaussian noise,
blur, uneven illumination and optional occlusion), at any frame size, and returns the
ground truth the vision pipeline is scored against.

It depends on the layout only (never on the physics), so vision tests and benchmarks
can generate videos without the simulator: :func:`synthetic_video` moves the robot by a
bounded random walk inside the channel, with abrupt jumps and occlusions on request.
:func:`full_frame` draws a whole camera frame instead of one cropped to the chip: a
vignetted round field of view in a dark surround, inlet/outlet ports, a dark-bordered
rectangle below the chip (issue 14's frame).

Coordinates: the layout mask is letterboxed into the frame with
``frame = (mask + 0.5) * scale + offset - 0.5``: pixel centres at integers in both, so
mask pixel ``i`` covers ``[i - 0.5, i + 0.5)``; positions are ``(x, y)``.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from scipy import ndimage as ndi

from microdreamer.layouts import Layout


@dataclass(frozen=True)
class MicroscopeStyle:
    """How a frame looks. Grey levels are 0..255 before illumination and noise.

    Attributes:
        walls: ``"outline"`` (bright field, walls shown as thin dark outlines, like the
            real racetrack photo) or ``"filled"`` (walls uniformly dark).
        field_level: brightness of the channel (free space).
        wall_level: brightness inside walls (outline style: PDMS, close to the field;
            filled style: dark).
        line_level: darkness at the centre of an outline.
        line_px: outline thickness (frame px, FWHM of its profile).
        robot_level: darkness of the bubble cluster.
        noise_sigma: Gaussian sensor noise (grey levels).
        blur_sigma: Gaussian defocus blur (frame px; 0 = none).
        illumination: peak-to-peak relative variation of the uneven illumination
            (a tilted plane plus vignetting; 0 = flat).
        n_debris: static dark specks and fibres stuck in the chip.
        n_small_bubbles: small stray bubbles (distractors) drifting in the channel.
        crosshair: draw the eyepiece crosshair through the frame centre (as in the photo).
    """

    walls: str = "outline"
    field_level: float = 200.0
    wall_level: float = 196.0
    line_level: float = 95.0
    line_px: float = 2.0
    robot_level: float = 45.0
    noise_sigma: float = 3.0
    blur_sigma: float = 0.7
    illumination: float = 0.15
    n_debris: int = 40
    n_small_bubbles: int = 3
    crosshair: bool = False

    def __post_init__(self) -> None:
        if self.walls not in ("outline", "filled"):
            raise ValueError(f"MicroscopeStyle.walls must be 'outline' or 'filled', "
                             f"got '{self.walls}'")


FILLED = MicroscopeStyle(walls="filled", wall_level=85.0)


@dataclass
class FrameTruth:
    """Ground truth of one rendered frame.

    Attributes:
        center: robot centre (x, y) in frame px, None if no robot was drawn.
        radius: robot radius in frame px.
        bbox: (x, y, w, h) integer box around the cluster in frame px.
        visible: False when an occluder hides the robot centre.
        mask_xy: robot centre in layout-mask px.
        occluder: (x, y, w, h) of the occluding patch, or None.
    """

    center: np.ndarray | None
    radius: float
    bbox: tuple[int, int, int, int] | None
    visible: bool
    mask_xy: np.ndarray | None
    occluder: tuple[int, int, int, int] | None = None


@dataclass
class _Cluster:
    """Shape of one bubble cluster relative to its centre, in units of its radius."""

    bumps: np.ndarray  # (K, 3): dx, dy, r of rim bubbles
    specks: np.ndarray  # (L, 3): dx, dy, r of bright bubble centres (internal texture)


class MicroscopeRenderer:
    """Renders microscope frames of one layout at a fixed frame size.

    Args:
        layout: the chip.
        frame_size: (width, height) of the frames in px.
        style: the look; see :class:`MicroscopeStyle`.
        fill: fraction of the frame the chip spans along its limiting side (the rest is
            wall / outside the chip).
        seed: seeds the static debris, illumination tilt and cluster shape.
    """

    def __init__(self, layout: Layout, frame_size: tuple[int, int] = (640, 480),
                 style: MicroscopeStyle | None = None, fill: float = 0.92,
                 seed: int = 0) -> None:
        w, h = int(frame_size[0]), int(frame_size[1])
        if w < 8 or h < 8:
            raise ValueError(f"frame_size must be at least 8x8 px, got {frame_size}")
        self.layout = layout
        self.size = (w, h)
        self.style = style or MicroscopeStyle()
        self.rng = np.random.default_rng(seed)
        mh, mw = layout.mask.shape
        self.scale = fill * min(w / mw, h / mh)
        self.offset = np.array([(w - mw * self.scale) / 2, (h - mh * self.scale) / 2])
        self.free = self._free_at_frame()
        self._background = self._draw_chip()
        self._gain = self._illumination()
        self.cluster = self._cluster_shape()

    # ------------------------------------------------------------------ geometry
    def mask_to_frame(self, xy: np.ndarray) -> np.ndarray:
        """Layout-mask px (..., 2) to frame px (both with pixel centres at integers)."""
        return (np.asarray(xy, np.float64) + 0.5) * self.scale + self.offset - 0.5

    def frame_to_mask(self, xy: np.ndarray) -> np.ndarray:
        """Frame px (..., 2) to layout-mask px."""
        return (np.asarray(xy, np.float64) + 0.5 - self.offset) / self.scale - 0.5

    def calibration_crop(self) -> tuple[int, int, int, int]:
        """(x, y, w, h) of the chip region in the frame, rounded to whole pixels."""
        mh, mw = self.layout.mask.shape
        x, y = (int(round(v)) for v in self.offset)
        return x, y, int(round(mw * self.scale)), int(round(mh * self.scale))

    def _free_at_frame(self) -> np.ndarray:
        """Free-space truth at frame resolution (smooth boundary via linear resampling)."""
        return _resample_mask(self.layout.mask, self.scale, self.offset, self.size)

    def signed_distance(self) -> np.ndarray:
        """Signed distance (frame px) to the channel boundary, > 0 inside free space."""
        return _signed_distance(self.free)

    # ------------------------------------------------------------------ static parts
    def _draw_chip(self) -> np.ndarray:
        s = self.style
        img = _wall_image(self.free, self.signed_distance(), s)
        w, h = self.size
        _draw_debris(img, self.rng, s.n_debris)
        if s.crosshair:
            level = 0.7 * s.field_level
            cv2.line(img, (0, h // 2), (w - 1, h // 2), level, 1)
            cv2.line(img, (w // 2, 0), (w // 2, h - 1), level, 1)
        return img

    def _illumination(self) -> np.ndarray:
        w, h = self.size
        a = self.style.illumination
        if a <= 0:
            return np.ones((h, w), np.float32)
        ang = self.rng.uniform(0, 2 * math.pi)
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
        u = ((xs - w / 2) * math.cos(ang) + (ys - h / 2) * math.sin(ang)) / max(w, h)
        r2 = ((xs - w / 2) ** 2 + (ys - h / 2) ** 2) / (0.25 * (w * w + h * h))
        gain = 1.0 + a * 0.6 * u * 2 - a * 0.4 * r2
        return (gain / gain.max()).astype(np.float32)

    def _cluster_shape(self) -> _Cluster:
        rng = self.rng
        k = int(rng.integers(3, 6))
        angles = (np.arange(k) / k) * 2 * np.pi + rng.uniform(0, 2 * np.pi)
        angles += rng.normal(0, 0.2, k)
        bumps = np.stack([0.8 * np.cos(angles), 0.8 * np.sin(angles),
                          rng.uniform(0.22, 0.3, k)], axis=1)
        n = int(rng.integers(3, 7))
        rad = 0.55 * np.sqrt(rng.uniform(0, 1, n))
        th = rng.uniform(0, 2 * np.pi, n)
        specks = np.stack([rad * np.cos(th), rad * np.sin(th), rng.uniform(0.08, 0.16, n)],
                          axis=1)
        return _Cluster(bumps, specks)

    def chip_image(self, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """A frame of the empty chip (no robot, no stray bubbles) and its free-space truth.

        Returns ``(image (H, W) uint8, free (H, W) bool)``.
        """
        frame, _ = self.render(None, 0.0, rng=np.random.default_rng(seed), small_bubbles=[])
        return frame, self.free.copy()

    # ------------------------------------------------------------------ frames
    def render(self, robot_xy: np.ndarray | None, robot_radius_px: float,
               rng: np.random.Generator | None = None,
               occluder: tuple[int, int, int, int] | None = None,
               small_bubbles: Sequence[tuple[float, float, float]] | None = None,
               color: bool = False) -> tuple[np.ndarray, FrameTruth]:
        """Render one frame.

        Args:
            robot_xy: robot centre in layout-mask px, or None for no robot.
            robot_radius_px: robot radius in layout-mask px.
            rng: noise source (defaults to the renderer's own).
            occluder: (x, y, w, h) frame-px patch hidden by an out-of-focus glare.
            small_bubbles: stray bubbles as (x, y, r) in frame px; None draws
                ``style.n_small_bubbles`` at random free places.
            color: return BGR (H, W, 3) like a colour camera instead of grey (H, W).

        Returns:
            ``(frame uint8, FrameTruth)``.
        """
        s = self.style
        rng = rng if rng is not None else self.rng
        img = self._background.copy()
        w, h = self.size
        if small_bubbles is None:
            small_bubbles = self.random_small_bubbles(rng, robot_radius_px * self.scale)
        for bx, by, br in small_bubbles:
            _soft_disk(img, bx, by, br, s.robot_level + 30.0, 0.6)
        truth_center = None
        bbox = None
        rad_f = float(robot_radius_px) * self.scale
        if robot_xy is not None and rad_f > 0:
            c = self.mask_to_frame(np.asarray(robot_xy, np.float64).reshape(2))
            truth_center = c
            self._draw_cluster(img, c, rad_f)
            ext = rad_f * 1.1
            x0, y0 = int(math.floor(c[0] - ext)), int(math.floor(c[1] - ext))
            x1, y1 = int(math.ceil(c[0] + ext)), int(math.ceil(c[1] + ext))
            bbox = (x0, y0, x1 - x0, y1 - y0)
        visible = truth_center is not None
        if occluder is not None:
            ox, oy, ow, oh = (int(v) for v in occluder)
            patch = img[max(0, oy):oy + oh, max(0, ox):ox + ow]
            patch[...] = 0.97 * s.field_level
            if truth_center is not None:
                cx, cy = truth_center
                visible = not (ox <= cx < ox + ow and oy <= cy < oy + oh)
        img *= self._gain
        if s.blur_sigma > 0:
            img = cv2.GaussianBlur(img, (0, 0), s.blur_sigma)
        if s.noise_sigma > 0:
            img += rng.normal(0.0, s.noise_sigma, img.shape).astype(np.float32)
        frame = np.clip(img, 0, 255).astype(np.uint8)
        if color:
            frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
        mask_xy = None if robot_xy is None else np.asarray(robot_xy, np.float64).reshape(2)
        return frame, FrameTruth(truth_center, rad_f, bbox, visible, mask_xy, occluder)

    def random_small_bubbles(self, rng: np.random.Generator, robot_radius_frame: float
                             ) -> list[tuple[float, float, float]]:
        """``style.n_small_bubbles`` stray bubbles (x, y, r) at random free places."""
        out = []
        ys, xs = np.nonzero(self.free)
        if len(xs) == 0:
            return out
        r_max = max(1.0, 0.35 * robot_radius_frame if robot_radius_frame > 0 else 2.5)
        for _ in range(self.style.n_small_bubbles):
            i = int(rng.integers(len(xs)))
            out.append((float(xs[i]), float(ys[i]), float(rng.uniform(0.8, 1.0) * r_max)))
        return out

    def _draw_cluster(self, img: np.ndarray, c: np.ndarray, r: float) -> None:
        s = self.style
        _soft_disk(img, c[0], c[1], r * 0.92, s.robot_level, 0.7)
        for dx, dy, br in self.cluster.bumps:
            _soft_disk(img, c[0] + dx * r, c[1] + dy * r, br * r, s.robot_level, 0.7)
        # Bright centres of the individual bubbles: texture that CSRT can lock onto.
        for dx, dy, br in self.cluster.specks:
            _soft_disk(img, c[0] + dx * r, c[1] + dy * r, max(br * r, 0.6),
                       s.robot_level + 55.0, 0.5, blend=True)


def _resample_mask(mask: np.ndarray, scale: float, offset: np.ndarray,
                   size: tuple[int, int]) -> np.ndarray:
    """A layout mask placed at ``frame = (mask + 0.5) * scale + offset - 0.5`` in a frame
    of ``size`` (w, h), sampled bilinearly (smooth boundary), as bool."""
    w, h = size
    # Inverse map of every frame pixel centre into the mask, sampled bilinearly.
    m = cv2.copyMakeBorder(mask.astype(np.float32), 1, 1, 1, 1, cv2.BORDER_CONSTANT,
                           value=0.0)
    a = 1.0 / scale
    mat = np.array([[a, 0, (-offset[0]) * a - 0.5 + 1 + 0.5 * a],
                    [0, a, (-offset[1]) * a - 0.5 + 1 + 0.5 * a]], np.float64)
    # warpAffine with WARP_INVERSE_MAP: dst(x, y) = src(mat @ (x, y, 1)).
    f = cv2.warpAffine(m, mat, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    return f > 0.5


def _signed_distance(free: np.ndarray) -> np.ndarray:
    inside = ndi.distance_transform_edt(free) - 0.5
    outside = ndi.distance_transform_edt(~free) - 0.5
    return np.where(free, inside, -outside).astype(np.float32)


def _wall_image(free: np.ndarray, d: np.ndarray, s: MicroscopeStyle) -> np.ndarray:
    """Grey levels (float32) of channel and walls in ``s``'s look; ``d``: signed distance."""
    if s.walls == "outline":
        img = np.where(free, s.field_level, s.wall_level).astype(np.float32)
        sigma = max(s.line_px, 0.5) / 2.355  # FWHM -> sigma
        line = np.exp(-0.5 * (d / sigma) ** 2)
        return img - (img - s.line_level) * line
    soft = 1.0 / (1.0 + np.exp(np.clip(-d / 0.6, -30, 30)))
    img = s.wall_level + (s.field_level - s.wall_level) * soft
    return img.astype(np.float32)


def _draw_debris(img: np.ndarray, rng: np.random.Generator, n: int) -> None:
    """Static debris: dark specks anywhere, a few thin fibres (as in the real photo)."""
    h, w = img.shape
    for _ in range(n):
        x, y = rng.uniform(0, w), rng.uniform(0, h)
        level = float(rng.uniform(90, 170))
        if rng.uniform() < 0.15:
            pts = [(x, y)]
            ang = rng.uniform(0, 2 * math.pi)
            for _ in range(int(rng.integers(3, 7))):
                ang += rng.normal(0, 0.4)
                x, y = x + 4 * math.cos(ang), y + 4 * math.sin(ang)
                pts.append((x, y))
            cv2.polylines(img, [np.round(np.array(pts) * 16).astype(np.int32)], False,
                          level, thickness=1, lineType=cv2.LINE_AA, shift=4)
        else:
            r = float(rng.uniform(0.6, 2.2))
            cv2.circle(img, (int(x * 16), int(y * 16)), int(r * 16), level, -1,
                       lineType=cv2.LINE_AA, shift=4)


def _soft_disk(img: np.ndarray, cx: float, cy: float, r: float, level: float,
               soft: float, blend: bool = False) -> None:
    """Paint a disk of grey ``level`` with a logistic edge of width ``soft`` px."""
    h, w = img.shape
    ext = r + 4 * soft + 1
    x0, x1 = max(0, int(cx - ext)), min(w, int(cx + ext) + 2)
    y0, y1 = max(0, int(cy - ext)), min(h, int(cy + ext) + 2)
    if x0 >= x1 or y0 >= y1:
        return
    ys, xs = np.mgrid[y0:y1, x0:x1].astype(np.float32)
    d = np.sqrt((xs - cx) ** 2 + (ys - cy) ** 2) - r
    a = 1.0 / (1.0 + np.exp(np.clip(d / max(soft, 1e-3), -30, 30)))
    patch = img[y0:y1, x0:x1]
    if blend:
        patch += (level - patch) * a * 0.8
    else:
        np.minimum(patch, patch + (level - patch) * a, out=patch)


# ====================================================================== videos


@dataclass
class VideoSpec:
    """A synthetic tracking video.

    Attributes:
        n_frames: frames to render.
        frame_size: (width, height).
        robot_radius_px: robot radius in layout-mask px.
        speed_px: mean robot speed per frame (mask px).
        jump_frames: frames at which the robot jumps abruptly to a far free place.
        occlusion: (start, length) frame ranges during which a glare hides the robot.
        style: the look of the frames.
        seed: seeds motion, noise and the renderer.
    """

    n_frames: int = 200
    frame_size: tuple[int, int] = (640, 480)
    robot_radius_px: float = 6.0
    speed_px: float = 1.0
    jump_frames: tuple[int, ...] = ()
    occlusion: tuple[tuple[int, int], ...] = ()
    style: MicroscopeStyle = field(default_factory=MicroscopeStyle)
    seed: int = 0


def synthetic_video(layout: Layout, spec: VideoSpec | None = None
                    ) -> Iterator[tuple[np.ndarray, FrameTruth]]:
    """Yield ``(frame, FrameTruth)`` for a robot wandering the channel of ``layout``.

    The robot moves by a smoothed random walk restricted to where it fits (clearance
    >= its radius); at ``spec.jump_frames`` it teleports at least a quarter of the chip
    away (forcing re-detection); during ``spec.occlusion`` windows a glare patch covers it.
    """
    spec = spec or VideoSpec()
    rng = np.random.default_rng(spec.seed)
    ren = MicroscopeRenderer(layout, spec.frame_size, spec.style, seed=spec.seed)
    r = spec.robot_radius_px
    ok = layout.clearance >= r + 0.5
    ys, xs = np.nonzero(ok)
    if len(xs) == 0:
        raise ValueError(f"layout '{layout.name}' has no place wide enough for a robot of "
                         f"radius {r} px")
    i = int(rng.integers(len(xs)))
    pos = np.array([xs[i], ys[i]], np.float64)
    vel = rng.normal(0, spec.speed_px, 2)
    diag = math.hypot(*layout.mask.shape)
    bubbles = ren.random_small_bubbles(rng, r * ren.scale)
    occ_rect = None
    for t in range(spec.n_frames):
        if t in spec.jump_frames:
            far = np.hypot(xs - pos[0], ys - pos[1]) > 0.25 * diag
            cand = np.nonzero(far)[0] if far.any() else np.arange(len(xs))
            j = int(cand[rng.integers(len(cand))])
            pos = np.array([xs[j], ys[j]], np.float64)
        else:
            vel = 0.8 * vel + rng.normal(0, 0.6 * spec.speed_px, 2)
            n = np.hypot(*vel)
            if n > 3 * spec.speed_px:
                vel *= 3 * spec.speed_px / n
            trial = pos + vel
            if layout.clearance_at(trial) >= r + 0.5:
                pos = trial
            else:
                vel = -vel
        # Stray bubbles drift too, so they are not static background.
        bubbles = [(x + rng.normal(0, 0.5), y + rng.normal(0, 0.5), br) for x, y, br in bubbles]
        occluding = any(a <= t < a + n for a, n in spec.occlusion)
        if occluding:
            if occ_rect is None:
                c = ren.mask_to_frame(pos)
                side = int(math.ceil(6 * r * ren.scale))
                occ_rect = (int(c[0] - side / 2), int(c[1] - side / 2), side, side)
        else:
            occ_rect = None
        yield ren.render(pos, r, rng=rng, occluder=occ_rect, small_bubbles=bubbles)


def with_levels(style: MicroscopeStyle, **kw) -> MicroscopeStyle:
    """A copy of ``style`` with fields replaced (noise, blur, illumination ...)."""
    return replace(style, **kw)


# ====================================================================== full frames


@dataclass
class FullFrame:
    """A whole camera frame around one or more chips, with ground truth.

    Attributes:
        image: uint8 (H, W) grey frame.
        truth: bool (H, W), the chips' channels (the chip bodies, without the ports).
        free: bool (H, W), all free channel space: ``truth`` plus the inlet/outlet ports.
        fov: (cx, cy, r) of the circular field of view, frame px.
        chips: (x, y, w, h) of each chip's box, frame px.
        below: (x, y, w, h) of the dark-bordered rectangle below the chips, or None.
        scales, offsets: per chip, ``frame = (mask + 0.5) * scale + offset - 0.5``.
    """

    image: np.ndarray
    truth: np.ndarray
    free: np.ndarray
    fov: tuple[float, float, float]
    chips: list[tuple[int, int, int, int]]
    below: tuple[int, int, int, int] | None
    scales: list[float]
    offsets: list[np.ndarray]

    def mask_to_frame(self, xy: np.ndarray, chip: int = 0) -> np.ndarray:
        """Layout-mask px (..., 2) of chip ``chip`` to frame px."""
        return (np.asarray(xy, np.float64) + 0.5) * self.scales[chip] + self.offsets[chip] - 0.5


def full_frame(chips: Layout | Sequence[Layout], size: tuple[int, int] = (1920, 1080), *,
               chip_px: float | None = None, fov_radius: float | None = None,
               vignette: float = 0.45, ports: bool = True, port_frac: float = 0.4,
               below: bool = True, style: MicroscopeStyle | None = None,
               seed: int = 0) -> FullFrame:
    """A full camera frame as the bench camera shows it, not cropped to the chip.

    The eyepiece's circular field of view (radius ``fov_radius``, default 0.49 x the
    frame height, so the circle fits the frame) is bright in the middle and falls off
    toward its rim by ``vignette`` (relative; a quadratic fall-off), and is dark outside.
    In it the chips are stacked top to bottom (each ``chip_px`` frame px along its longer
    side), each with two inlet/outlet ports (``ports``): narrow channels
    (``port_frac`` x the channel's width there) leaving its leftmost and rightmost channel
    pixel horizontally and running out of the field of view. With ``below``, a
    rectangle with a thick dark border (a glass edge or a second structure) lies under
    the chips. Walls, outlines, debris, blur and noise follow ``style`` (outline style by
    default); everything is seeded by ``seed``.
    """
    lays = [chips] if isinstance(chips, Layout) else list(chips)
    if not lays:
        raise ValueError("full_frame needs at least one layout")
    s = style or MicroscopeStyle()
    w, h = int(size[0]), int(size[1])
    rng = np.random.default_rng(seed)
    r = float(fov_radius) if fov_radius is not None else 0.49 * h
    cx = w / 2 + rng.uniform(-0.02, 0.02) * r
    cy = h / 2 + rng.uniform(-0.02, 0.02) * r
    # Stack the chips (and the rectangle) in a column that fits the circle.
    n = len(lays)
    side = chip_px if chip_px is not None else (0.8 if n == 1 else 0.62) * r
    gap = 0.08 * r
    sizes = []
    for lay in lays:
        mh, mw = lay.mask.shape
        scale = side / max(mh, mw)
        sizes.append((scale, mw * scale, mh * scale))
    rect_h = 0.55 * r if below else 0.0
    total = sum(sz[2] for sz in sizes) + gap * (n - 1) + (gap + rect_h if below else 0.0)
    y = cy - total / 2
    scales, offsets, boxes = [], [], []
    truth = np.zeros((h, w), bool)
    for scale, cw, ch in sizes:
        off = np.array([cx - cw / 2, y])
        scales.append(scale)
        offsets.append(off)
        boxes.append((int(round(off[0])), int(round(off[1])), int(round(cw)),
                      int(round(ch))))
        y += ch + gap
        truth |= _resample_mask(lays[len(scales) - 1].mask, scale, off, (w, h))
    free = truth.copy()
    if ports:
        for lay, scale, off in zip(lays, scales, offsets, strict=True):
            for p in _port_lines(lay, scale, off, port_frac, cx, r):
                cv2.line(free.view(np.uint8), p[0], p[1], 1, p[2])
    # OpenCV's exact distance transform: scipy's takes seconds at 1920x1080.
    d = (cv2.distanceTransform(free.view(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
         - cv2.distanceTransform((~free).view(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE))
    img = _wall_image(free, d - np.where(free, 0.5, -0.5).astype(np.float32), s)
    rect = None
    if below:
        # As wide as fits inside the circle at its bottom edge, at most 1.3 chips wide.
        y0, y1 = y, y + rect_h
        half = math.sqrt(max(0.0, (0.93 * r) ** 2 - (y1 - cy) ** 2))
        half = min(half, 0.65 * max(sz[1] for sz in sizes))
        rect = (int(round(cx - half)), int(round(y0)), int(round(2 * half)),
                int(round(rect_h)))
        x0, ry0, rw, rh = rect
        img[ry0:ry0 + rh, x0:x0 + rw] = 0.93 * s.field_level
        t = max(4, int(round(0.012 * r)))
        cv2.rectangle(img, (x0, ry0), (x0 + rw, ry0 + rh), 0.3 * s.field_level, t)
    _draw_debris(img, rng, int(s.n_debris * w * h / (640 * 480)))
    # Vignetted field of view: quadratic fall-off inside, a soft dark rim outside.
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    rho = np.sqrt((xs - cx) ** 2 + (ys - cy) ** 2) / r
    tilt = 1.0 + s.illumination * 0.3 * ((xs - cx) / r) * rng.choice([-1.0, 1.0])
    inside = 1.0 / (1.0 + np.exp(np.clip((rho - 1.0) * r / 3.0, -30, 30)))
    gain = (1.0 - vignette * np.minimum(rho, 1.0) ** 2) * tilt
    # Nothing shows beyond the rim (the field stop), only a faint dark level.
    img = (img * gain * inside + 0.06 * s.field_level * (1.0 - inside)).astype(np.float32)
    if s.blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), s.blur_sigma)
    if s.noise_sigma > 0:
        img += rng.normal(0.0, s.noise_sigma, img.shape).astype(np.float32)
    image = np.clip(img, 0, 255).astype(np.uint8)
    return FullFrame(image, truth, free, (cx, cy, r), boxes, rect, scales, offsets)


def _port_lines(lay: Layout, scale: float, off: np.ndarray, frac: float, cx: float,
                r: float) -> list[tuple[tuple[int, int], tuple[int, int], int]]:
    """Inlet/outlet port channels as (start, end, thickness) lines in frame px: from the
    channel's leftmost pixel leftward and from its rightmost pixel rightward, out of the
    field of view (centre x ``cx``, radius ``r``), ``frac`` x the channel's local width."""
    ys, xs = np.nonzero(lay.mask)
    out = []
    for col, end in ((xs.min(), -1), (xs.max(), 1)):
        rows = ys[xs == col]
        row = rows[np.argmin(np.abs(rows - np.median(rows)))]
        width = 2.0 * float(lay.half_width[row, col])
        px = (np.array([col, row], np.float64) + 0.5) * scale + off - 0.5
        thick = max(3, int(round(frac * width * scale)))
        x1 = cx + end * 1.05 * r  # a little beyond the rim: the port leaves the view
        out.append(((int(round(px[0])), int(round(px[1]))), (int(round(x1)),
                                                                int(round(px[1]))), thick))
    return out
