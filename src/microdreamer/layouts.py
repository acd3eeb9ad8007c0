"""Chip layouts: a free-space mask with a physical scale, start positions and targets.

A :class:`Layout` is what every other part of microdreamer navigates in: the simulator
checks walls against it, the renderer draws it, rewards and the planner use its geodesic
distance fields, and the vision pipeline produces one from a microscope photo.

Conventions: ``mask[y, x]`` is True in free channel space; positions are ``(x, y)`` in
pixels of the mask (float, pixel centres at integers), ``+y`` pointing down as in images.
``um_per_px`` converts to micrometres.

Generators (all seeded and reproducible): :func:`maze`, :func:`vascular`,
:func:`racetrack`, :func:`aneurysm`, :func:`channel`; :func:`from_mask` loads a
user-drawn PNG or NumPy mask (free space white).
"""

from __future__ import annotations

import math
import warnings
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage as ndi
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra


class LayoutError(ValueError):
    """A layout (mask, starts, targets, ports) that cannot be used, with the reason and fix."""


# Geodesic fields are computed on a grid coarsened to at most this many cells per side,
# so that a field costs a few milliseconds whatever the mask resolution.
_GEO_MAX_SIDE = 128
_GEO_CACHE_SIZE = 256


@dataclass
class Layout:
    """A chip: free-space mask, scale, start and target sets, and optional flow ports.

    Attributes:
        mask: bool array (H, W), True where the channel is free.
        um_per_px: micrometres per mask pixel.
        starts: (N, 2) float array of candidate start positions (x, y) in px.
        targets: (M, 2) float array of candidate targets (x, y) in px.
        name: a short label.
        inlet: optional bool mask (H, W) of the pixels where flow enters.
        outlet: optional bool mask (H, W) of the pixels where flow leaves.
    """

    mask: np.ndarray
    um_per_px: float
    starts: np.ndarray
    targets: np.ndarray
    name: str = "custom"
    inlet: np.ndarray | None = None
    outlet: np.ndarray | None = None
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.mask = np.ascontiguousarray(np.asarray(self.mask, dtype=bool))
        if self.mask.ndim != 2:
            raise LayoutError(f"layout '{self.name}': mask must be 2-D (H, W), got shape "
                              f"{self.mask.shape}; convert a colour image to grey first")
        if not (np.isfinite(self.um_per_px) and self.um_per_px > 0):
            raise LayoutError(f"layout '{self.name}': um_per_px must be > 0, got {self.um_per_px}")
        self.um_per_px = float(self.um_per_px)
        self.starts = _points(self.starts, "starts", self.name)
        self.targets = _points(self.targets, "targets", self.name)
        for port in ("inlet", "outlet"):
            value = getattr(self, port)
            if value is not None:
                value = np.asarray(value, dtype=bool)
                if value.shape != self.mask.shape:
                    raise LayoutError(f"layout '{self.name}': {port} mask has shape "
                                      f"{value.shape}, expected the mask's {self.mask.shape}")
                setattr(self, port, value & self.mask)

    # ------------------------------------------------------------------ geometry
    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the mask in pixels."""
        return self.mask.shape  # type: ignore[return-value]

    @property
    def size_um(self) -> tuple[float, float]:
        """(width, height) of the chip in micrometres."""
        h, w = self.mask.shape
        return w * self.um_per_px, h * self.um_per_px

    @property
    def clearance(self) -> np.ndarray:
        """Distance (px) from each pixel centre to the nearest wall pixel (0 on walls).

        A disk of radius r centred at p is inside free space iff ``clearance(p) >= r``
        (up to half a pixel). The border of the image counts as wall.
        """
        if "clearance" not in self._cache:
            padded = np.pad(self.mask, 1, constant_values=False)
            dist = ndi.distance_transform_edt(padded)[1:-1, 1:-1]
            # Measure to the wall pixel's edge rather than its centre.
            self._cache["clearance"] = np.maximum(dist - 0.5, 0.0).astype(np.float32)
        return self._cache["clearance"]

    @property
    def half_width(self) -> np.ndarray:
        """Local channel half-width (px): the clearance at the nearest medial-axis pixel."""
        if "half_width" not in self._cache:
            dist = self.clearance + 0.5
            ridge = self.mask & (dist >= ndi.maximum_filter(dist, size=3) - 1e-6)
            if not ridge.any():
                ridge = self.mask
            _, (iy, ix) = ndi.distance_transform_edt(~ridge, return_indices=True)
            self._cache["half_width"] = np.maximum(dist[iy, ix], 1.0).astype(np.float32)
        return self._cache["half_width"]

    def clearance_at(self, xy: np.ndarray) -> np.ndarray:
        """Bilinear clearance (px) at positions ``xy`` of shape (..., 2)."""
        return bilinear(self.clearance, xy)

    def free_for(self, radius_px: float) -> np.ndarray:
        """Bool mask of pixel centres where a disk of ``radius_px`` fits."""
        return self.clearance >= radius_px

    def component_of(self, radius_px: float) -> tuple[np.ndarray, int]:
        """Labels (8-connected) of the space where a robot of ``radius_px`` fits."""
        key = ("labels", round(float(radius_px), 3))
        if key not in self._cache:
            labels, n = ndi.label(self.free_for(radius_px), structure=np.ones((3, 3)))
            self._cache[key] = (labels, n)
        return self._cache[key]

    # ------------------------------------------------------------------ geodesics
    def distance_field(self, target_xy: np.ndarray, radius_px: float = 0.0,
                       continued: bool = False) -> np.ndarray:
        """Geodesic distance (px) from every pixel to ``target_xy`` through free space.

        The path is restricted to where a robot of ``radius_px`` fits; unreachable pixels
        hold ``inf``, or with ``continued`` the value of the nearest reachable pixel plus
        the straight distance to it (:func:`continue_field`). Computed once per (target,
        radius) on a grid of at most 128 cells a side (8-connected Dijkstra, so within ~8%
        of the true length) and cached; pixel values are upsampled from that grid plus the
        straight distance to the cell centre.
        """
        target_xy = np.asarray(target_xy, dtype=np.float64).reshape(2)
        step = self._geo_step()
        key = ("geo", int(target_xy[0] // step), int(target_xy[1] // step),
               round(float(radius_px), 3), continued)
        cache: OrderedDict = self._cache.setdefault("geo_lru", OrderedDict())
        if key in cache:
            cache.move_to_end(key)
            return cache[key]
        if continued:
            field_ = continue_field(self.distance_field(target_xy, radius_px))[0]
        else:
            field_ = self._compute_distance_field(target_xy, radius_px, step)
        cache[key] = field_
        if len(cache) > _GEO_CACHE_SIZE:
            cache.popitem(last=False)
        return field_

    def geodesic_distance(self, xy: np.ndarray, target_xy: np.ndarray,
                          radius_px: float = 0.0) -> np.ndarray:
        """Geodesic distance (px) from positions ``xy`` (..., 2) to ``target_xy``."""
        return bilinear(self.distance_field(target_xy, radius_px), xy)

    def _geo_step(self) -> int:
        return max(1, math.ceil(max(self.mask.shape) / _GEO_MAX_SIDE))

    def _graph(self, radius_px: float, step: int):
        key = ("graph", round(float(radius_px), 3), step)
        if key in self._cache:
            return self._cache[key]
        free = self.free_for(radius_px)
        h, w = free.shape
        gh, gw = math.ceil(h / step), math.ceil(w / step)
        padded = np.zeros((gh * step, gw * step), dtype=bool)
        padded[:h, :w] = free
        # A coarse cell is free if any of its pixels is: keeps 1-px corridors open.
        coarse = padded.reshape(gh, step, gw, step).any(axis=(1, 3))
        index = -np.ones(coarse.shape, dtype=np.int64)
        index[coarse] = np.arange(int(coarse.sum()))
        rows, cols, weights = [], [], []
        for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
            a = index[max(0, -dy):gh - max(0, dy), max(0, -dx):gw - max(0, dx)]
            b = index[max(0, dy):gh - max(0, -dy) or None, max(0, dx):gw - max(0, -dx) or None]
            b = b[: a.shape[0], : a.shape[1]]
            ok = (a >= 0) & (b >= 0)
            rows.append(a[ok])
            cols.append(b[ok])
            weights.append(np.full(int(ok.sum()), math.hypot(dx, dy) * step))
        n = int(coarse.sum())
        r, c, wts = np.concatenate(rows), np.concatenate(cols), np.concatenate(weights)
        graph = coo_matrix((wts, (r, c)), shape=(n, n)).tocsr()
        self._cache[key] = (graph, index, coarse)
        return self._cache[key]

    def _compute_distance_field(self, target_xy: np.ndarray, radius_px: float,
                                step: int) -> np.ndarray:
        graph, index, coarse = self._graph(radius_px, step)
        h, w = self.mask.shape
        gx = int(np.clip(target_xy[0] // step, 0, coarse.shape[1] - 1))
        gy = int(np.clip(target_xy[1] // step, 0, coarse.shape[0] - 1))
        if index[gy, gx] < 0:
            # Target cell blocked for this radius: start from the nearest reachable cell.
            if not coarse.any():
                return np.full((h, w), np.inf, dtype=np.float32)
            _, (iy, ix) = ndi.distance_transform_edt(~coarse, return_indices=True)
            gy, gx = int(iy[gy, gx]), int(ix[gy, gx])
        dist = dijkstra(graph, directed=False, indices=int(index[gy, gx]))
        coarse_field = np.full(coarse.shape, np.inf)
        coarse_field[coarse] = dist
        # Cells of the target itself measure straight distance; others add the offset to
        # their cell centre so that the field stays smooth at pixel resolution.
        full = np.repeat(np.repeat(coarse_field, step, axis=0), step, axis=1)[:h, :w]
        ys, xs = np.mgrid[0:h, 0:w]
        cx = (xs // step) * step + (step - 1) / 2.0
        cy = (ys // step) * step + (step - 1) / 2.0
        full = full + np.hypot(xs - cx, ys - cy)
        tcx, tcy = gx * step + (step - 1) / 2.0, gy * step + (step - 1) / 2.0
        in_target_cell = (xs // step == gx) & (ys // step == gy)
        full[in_target_cell] = np.hypot(xs - target_xy[0], ys - target_xy[1])[in_target_cell]
        full = full + np.where(in_target_cell, 0.0,
                               math.hypot(tcx - target_xy[0], tcy - target_xy[1]))
        return full.astype(np.float32)

    # ------------------------------------------------------------------ checks
    def validate(self, robot_radius_px: float) -> Layout:
        """Check the layout is usable by a robot of ``robot_radius_px``; return self.

        Raises :class:`LayoutError` naming the problem and the fix when the mask is
        empty, no free region fits the robot, a start or target sits in a wall, or no
        target can be reached from the starts.
        """
        name = self.name
        if not self.mask.any():
            raise LayoutError(f"layout '{name}': the mask has no free space (all black). Free "
                              "space must be white (>127) in a PNG or True in a NumPy mask; "
                              "invert the image if channels are drawn black")
        fits = self.free_for(robot_radius_px)
        if not fits.any():
            raise LayoutError(
                f"layout '{name}': no free region is wide enough for a robot of radius "
                f"{robot_radius_px:.1f} px ({robot_radius_px * self.um_per_px:.1f} um); the "
                f"widest channel has clearance {self.clearance.max():.1f} px. Use a smaller "
                "robot radius or a larger um_per_px, or widen the channels")
        if len(self.starts) == 0 or len(self.targets) == 0:
            raise LayoutError(f"layout '{name}': needs at least one start and one target")
        labels, _ = self.component_of(robot_radius_px)
        start_labels = self._labels_at(self.starts, labels, robot_radius_px, "start")
        target_labels = self._labels_at(self.targets, labels, robot_radius_px, "target")
        if not set(start_labels) & set(target_labels):
            raise LayoutError(f"layout '{name}': no target is reachable from any start for a "
                              f"robot of radius {robot_radius_px:.1f} px: they lie in "
                              "disconnected channels. Connect the channels or move the points")
        return self

    def _labels_at(self, points: np.ndarray, labels: np.ndarray, radius: float,
                   what: str) -> list[int]:
        h, w = labels.shape
        out = []
        for x, y in points:
            ix, iy = int(round(x)), int(round(y))
            if not (0 <= ix < w and 0 <= iy < h):
                raise LayoutError(f"layout '{self.name}': {what} ({x:.1f}, {y:.1f}) px lies "
                                  f"outside the {w}x{h} mask")
            if labels[iy, ix] == 0:
                raise LayoutError(f"layout '{self.name}': {what} ({x:.1f}, {y:.1f}) px is in "
                                  f"a wall or too close to one for a robot of radius "
                                  f"{radius:.1f} px (clearance "
                                  f"{self.clearance[iy, ix]:.1f} px); move it into the channel")
            out.append(int(labels[iy, ix]))
        return out

    # ------------------------------------------------------------------ I/O
    def save(self, path: str | Path) -> None:
        """Write the layout to ``.npz`` (``mask``, ``um_per_px``, ``starts``, ``targets``...)."""
        arrays = {"mask": self.mask, "um_per_px": np.float64(self.um_per_px),
                  "starts": self.starts, "targets": self.targets, "name": np.str_(self.name)}
        if self.inlet is not None:
            arrays["inlet"] = self.inlet
        if self.outlet is not None:
            arrays["outlet"] = self.outlet
        np.savez_compressed(path, **arrays)


def _points(value, what: str, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float32)
    if arr.size == 0:
        return np.zeros((0, 2), dtype=np.float32)
    if arr.ndim == 1 and arr.shape[0] == 2:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != 2 or not np.isfinite(arr).all():
        raise LayoutError(f"layout '{name}': {what} must be finite (x, y) pairs, shape (N, 2); "
                          f"got shape {arr.shape}")
    return arr


def continue_field(field_: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``field_`` continued where it is ``inf``: the value of the nearest finite pixel plus
    the straight distance to it; with that pixel's row and column for every pixel.

    A swarm can sit where its nominal size does not fit (against a wall, or shrunk into a
    gap). Measured there with the straight line instead, the distance jumped by up to half
    a chip diagonal in one step at a wall corner, and a progress reward paid for it. An
    all-``inf`` field is returned unchanged.
    """
    h, w = field_.shape
    ys, xs = np.mgrid[0:h, 0:w]
    finite = np.isfinite(field_)
    if finite.all() or not finite.any():
        return field_.astype(np.float64), ys, xs
    _, (iy, ix) = ndi.distance_transform_edt(~finite, return_indices=True)
    return field_[iy, ix].astype(np.float64) + np.hypot(xs - ix, ys - iy), iy, ix


def bilinear(grid: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Sample a 2-D ``grid[y, x]`` bilinearly at float positions ``xy`` (..., 2), clamped."""
    xy = np.asarray(xy, dtype=np.float64)
    h, w = grid.shape
    x = np.clip(xy[..., 0], 0, w - 1)
    y = np.clip(xy[..., 1], 0, h - 1)
    x0 = np.minimum(np.floor(x).astype(np.int64), w - 2) if w > 1 else np.zeros_like(x, int)
    y0 = np.minimum(np.floor(y).astype(np.int64), h - 2) if h > 1 else np.zeros_like(y, int)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = x - x0, y - y0
    top = grid[y0, x0] * (1 - fx) + grid[y0, x1] * fx
    bottom = grid[y1, x0] * (1 - fx) + grid[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def _edge_ports(mask: np.ndarray, side: str) -> np.ndarray:
    port = np.zeros_like(mask)
    if side == "left":
        port[:, 0] = mask[:, 0]
    elif side == "right":
        port[:, -1] = mask[:, -1]
    elif side == "top":
        port[0, :] = mask[0, :]
    elif side == "bottom":
        port[-1, :] = mask[-1, :]
    else:
        raise LayoutError(f"unknown port side '{side}': use left, right, top or bottom")
    return port


# ====================================================================== generators


def maze(cells: int | tuple[int, int] = 4, corridor_um: float = 80.0, wall_um: float = 20.0,
         um_per_px: float = 2.0, fixed_target: bool = False, seed: int = 0) -> Layout:
    """A perfect maze (one path between any two cells) by randomised depth-first search.

    Args:
        cells: number of cells per side, or (cols, rows). Difficulty grows with it.
        corridor_um: corridor width; wall_um: wall thickness.
        um_per_px: scale of the mask.
        seed: maze seed.

    Every cell centre is both a start and a target: the environment draws a start and a
    different target cell per episode, so a policy must read where the target is.
    ``fixed_target=True`` keeps only the bottom-right cell as the target (the corner
    farthest from the top-left start, as in the lab's maze).
    """
    cols, rows = (cells, cells) if isinstance(cells, int) else cells
    if cols < 1 or rows < 1:
        raise LayoutError(f"maze: cells must be >= 1, got {cells}")
    rng = np.random.default_rng(seed)
    cor = max(1, round(corridor_um / um_per_px))
    wall = max(1, round(wall_um / um_per_px))
    pitch = cor + wall
    h, w = rows * pitch + wall, cols * pitch + wall
    mask = np.zeros((h, w), dtype=bool)
    visited = np.zeros((rows, cols), dtype=bool)
    stack = [(0, 0)]
    visited[0, 0] = True

    def cell_slice(r: int, c: int) -> tuple[slice, slice]:
        return slice(wall + r * pitch, wall + r * pitch + cor), slice(wall + c * pitch,
                                                                      wall + c * pitch + cor)

    mask[cell_slice(0, 0)] = True
    while stack:
        r, c = stack[-1]
        options = [(r + dr, c + dc) for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1))
                   if 0 <= r + dr < rows and 0 <= c + dc < cols and not visited[r + dr, c + dc]]
        if not options:
            stack.pop()
            continue
        nr, nc = options[rng.integers(len(options))]
        visited[nr, nc] = True
        mask[cell_slice(nr, nc)] = True
        # Knock down the wall between the two cells.
        y0 = wall + min(r, nr) * pitch
        x0 = wall + min(c, nc) * pitch
        if nr != r:
            mask[y0:y0 + 2 * cor + wall, x0:x0 + cor] = True
        else:
            mask[y0:y0 + cor, x0:x0 + 2 * cor + wall] = True
        stack.append((nr, nc))
    centres = np.array([[wall + c * pitch + (cor - 1) / 2, wall + r * pitch + (cor - 1) / 2]
                        for r in range(rows) for c in range(cols)], dtype=np.float32)
    targets = centres[-1:] if fixed_target else centres
    return Layout(mask, um_per_px, starts=centres, targets=targets, name=f"maze{cols}x{rows}")


def distinct_mazes(cells: int | tuple[int, int], count: int, avoid: Sequence[int] = (),
                   max_seed: int = 1000, strict: bool = True, **kwargs) -> list[int]:
    """The first ``count`` seeds whose :func:`maze` masks differ from each other and from
    the mazes of the seeds in ``avoid`` (many seeds give the same small maze: a 3x2 grid
    has only a few perfect mazes that the depth-first search makes). ``kwargs`` go to
    :func:`maze`. When fewer exist up to ``max_seed``: ValueError, or with ``strict=False``
    the ones there are."""
    seen = {maze(cells, seed=s, **kwargs).mask.tobytes() for s in avoid}
    out: list[int] = []
    for seed in range(max_seed):
        key = maze(cells, seed=seed, **kwargs).mask.tobytes()
        if key not in seen:
            seen.add(key)
            out.append(seed)
            if len(out) == count:
                return out
    if not strict:
        return out
    raise ValueError(f"only {len(out)} distinct {cells} mazes (besides seeds {list(avoid)}) "
                     f"up to seed {max_seed}, asked for {count}: use larger cells")


def vascular(depth: int = 3, root_width_um: float = 80.0, narrowing: float = 0.794,
             length_um: float = 160.0, spread_deg: float = 35.0, um_per_px: float = 2.0,
             seed: int = 0) -> Layout:
    """A branching vessel tree: a root vessel bifurcating ``depth`` times.

    Daughter diameters follow ``narrowing`` times the parent (0.794 = Murray's law for a
    symmetric split, r_parent^3 = 2 r_child^3); branch angles and lengths jitter with the
    seed. The start is in the root vessel, targets at the leaf ends. Flow enters at the
    root and leaves through the leaves.
    """
    if depth < 1:
        raise LayoutError(f"vascular: depth must be >= 1, got {depth}")
    rng = np.random.default_rng(seed)
    segments: list[tuple[np.ndarray, np.ndarray, float]] = []
    leaves: list[np.ndarray] = []

    def grow(p: np.ndarray, angle: float, width: float, level: int) -> None:
        length = length_um * (0.85 ** level) * rng.uniform(0.85, 1.15)
        q = p + length * np.array([math.cos(angle), math.sin(angle)])
        segments.append((p, q, width))
        if level == depth:
            leaves.append(q)
            return
        spread = math.radians(spread_deg) * rng.uniform(0.8, 1.2)
        for sign in (-1, 1):
            grow(q, angle + sign * spread, width * narrowing, level + 1)

    grow(np.zeros(2), 0.0, root_width_um, 0)
    pts = np.array([s[0] for s in segments] + [s[1] for s in segments])
    margin = root_width_um
    lo = pts.min(axis=0) - margin
    hi = pts.max(axis=0) + margin
    lo[0] = 0.0  # the root vessel starts at the left edge (its inlet)
    w = int(math.ceil((hi[0] - lo[0]) / um_per_px))
    h = int(math.ceil((hi[1] - lo[1]) / um_per_px))
    canvas = np.zeros((h, w), dtype=np.uint8)

    def px(p: np.ndarray) -> tuple[int, int]:
        q = (p - lo) / um_per_px
        return int(round(q[0])), int(round(q[1]))

    for p, q, width in segments:
        thickness = max(1, int(round(width / um_per_px)))
        cv2.line(canvas, px(p), px(q), 255, thickness=thickness, lineType=cv2.LINE_8)
        cv2.circle(canvas, px(q), thickness // 2, 255, thickness=-1)
    # Extend the root to the left border so that it is an inlet.
    x0, y0 = px(segments[0][0])
    cv2.line(canvas, (0, y0), (x0, y0), 255, thickness=max(1, int(round(root_width_um /
                                                                        um_per_px))))
    mask = canvas > 0
    start = np.array([[root_width_um / um_per_px, y0]], dtype=np.float32)
    targets = np.array([px(leaf) for leaf in leaves], dtype=np.float32)
    leaf_r = max(2, int(round(root_width_um * narrowing ** depth / um_per_px / 2)))
    outlet = np.zeros_like(mask)
    for tx, ty in targets.astype(int):
        cv2.circle(outlet.view(np.uint8), (tx, ty), leaf_r, 1, thickness=-1)
    return Layout(mask, um_per_px, starts=start, targets=targets, name=f"vascular{depth}",
                  inlet=_edge_ports(mask, "left"), outlet=outlet & mask)


def racetrack(size_um: float = 320.0, track_um: float = 70.0, n_obstacles: int = 3,
              obstacle_um: float = 22.0, n_targets: int = 8, um_per_px: float = 2.0,
              robot_radius_um: float = 15.0, seed: int = 0) -> Layout:
    """A closed loop (rounded-square ring) with small obstacles and targets around it.

    Obstacles are square posts placed at random along the loop, off its centre line, and
    kept only where a robot of ``robot_radius_um`` can still pass them and reach every
    start and target. Targets and starts alternate evenly around the loop.
    """
    rng = np.random.default_rng(seed)
    n = int(round(size_um / um_per_px))
    t = track_um / um_per_px
    mask = np.zeros((n, n), dtype=np.uint8)
    outer_r = int(round(t))
    cv2.rectangle(mask, (0, 0), (n - 1, n - 1), 255, thickness=-1)
    inner = np.zeros_like(mask)
    lo, hi = int(round(t)), int(round(n - 1 - t))
    cv2.rectangle(inner, (lo, lo), (hi, hi), 255, thickness=-1)
    mask = (mask > 0) & ~(inner > 0)
    # Round the outer corners so that the loop has no dead corners.
    corner = np.zeros((n, n), dtype=np.uint8)
    c = outer_r
    for cx, cy in ((c, c), (n - 1 - c, c), (c, n - 1 - c), (n - 1 - c, n - 1 - c)):
        cv2.circle(corner, (cx, cy), c, 255, thickness=-1)
    corner_zone = np.zeros((n, n), dtype=bool)
    corner_zone[:c, :c] = corner_zone[:c, -c:] = corner_zone[-c:, :c] = corner_zone[-c:, -c:] = True
    mask &= ~corner_zone | (corner > 0)
    centre = (n - 1) / 2.0
    half = (n - 1 - t) / 2.0  # half side of the centre line square

    def loop_point(s: float) -> np.ndarray:
        """Point on the centre-line square at arc fraction s in [0, 1)."""
        s = (s % 1.0) * 4
        side, f = int(s), s - int(s)
        a = -half + 2 * half * f
        return centre + {0: np.array([a, -half]), 1: np.array([half, a]),
                         2: np.array([-a, half]), 3: np.array([-half, -a])}[side]

    fracs = np.arange(n_targets) / n_targets
    targets = np.array([loop_point(s) for s in fracs], dtype=np.float32)
    starts = np.array([loop_point(s + 0.5 / n_targets) for s in fracs], dtype=np.float32)
    points = np.concatenate([targets, starts])
    post = obstacle_um / um_per_px
    radius_px = robot_radius_um / um_per_px
    placed, tries = 0, 0
    # Rejection-sample posts: each must leave every start and target reachable.
    while placed < n_obstacles and tries < 50 * max(1, n_obstacles):
        tries += 1
        s = rng.uniform(0, 1)
        p = loop_point(s)
        side = int((s % 1.0) * 4)
        normal = np.array([0, 1]) if side in (0, 2) else np.array([1, 0])
        q = p + normal * rng.choice([-1, 1]) * t * 0.25
        x0, y0 = int(round(q[0] - post / 2)), int(round(q[1] - post / 2))
        trial = mask.copy()
        trial[max(0, y0):y0 + int(round(post)), max(0, x0):x0 + int(round(post))] = False
        probe = Layout(trial, um_per_px, points, points)
        labels, _ = probe.component_of(radius_px)
        at = labels[np.round(points[:, 1]).astype(int), np.round(points[:, 0]).astype(int)]
        if (at > 0).all() and len(set(at.tolist())) == 1:
            mask, placed = trial, placed + 1
    return Layout(mask, um_per_px, starts=starts, targets=targets, name="racetrack")


def aneurysm(vessel_um: float = 70.0, length_um: float = 360.0, sac_um: float = 110.0,
             neck_um: float = 50.0, um_per_px: float = 2.0, seed: int = 0) -> Layout:
    """A straight vessel with a saccular bulge (aneurysm) on its upper wall.

    As in the paper's chip: the target is in the cavity, the robot starts upstream in
    the vessel; flow runs left to right along the vessel. ``seed`` jitters the sac
    position along the vessel.
    """
    rng = np.random.default_rng(seed)
    w = int(round(length_um / um_per_px))
    sac_r = sac_um / 2 / um_per_px
    vessel = vessel_um / um_per_px
    h = int(round(vessel + 2 * sac_r + 0.3 * sac_r + 4))
    mask = np.zeros((h, w), dtype=np.uint8)
    y_top = h - int(round(vessel)) - 2
    mask[y_top:h - 2, :] = 255
    cx = int(round(w * rng.uniform(0.5, 0.65)))
    cy = int(round(y_top - sac_r * 0.85))
    cv2.circle(mask, (cx, cy), int(round(sac_r)), 255, thickness=-1)
    neck = int(round(neck_um / um_per_px / 2))
    mask[cy:y_top + 1, cx - neck:cx + neck + 1] = 255
    mask = mask > 0
    y_mid = (y_top + h - 3) / 2
    starts = np.array([[vessel * 0.8, y_mid]], dtype=np.float32)
    targets = np.array([[cx, cy]], dtype=np.float32)
    return Layout(mask, um_per_px, starts=starts, targets=targets, name="aneurysm",
                  inlet=_edge_ports(mask, "left"), outlet=_edge_ports(mask, "right"))


def channel(kind: str = "straight", width_um: float = 80.0, length_um: float = 400.0,
            bend_um: float = 80.0, upstream_target: bool = True, um_per_px: float = 2.0,
            seed: int = 0) -> Layout:
    """A straight or curved (S-shaped) channel with an inlet on the left, outlet right.

    ``upstream_target=True`` puts the start downstream and the target upstream, so the
    robot must swim against the flow (the paper's flow task); False the reverse.
    ``bend_um`` is the lateral amplitude of the S curve; ``seed`` jitters its phase.
    """
    if kind not in ("straight", "curved"):
        raise LayoutError(f"channel: kind must be 'straight' or 'curved', got '{kind}'")
    rng = np.random.default_rng(seed)
    w = int(round(length_um / um_per_px))
    width = width_um / um_per_px
    amp = bend_um / um_per_px if kind == "curved" else 0.0
    h = int(round(width + 2 * amp + 4))
    xs = np.arange(w)
    phase = rng.uniform(-0.3, 0.3) if kind == "curved" else 0.0
    centre_y = h / 2 + amp * np.sin(2 * np.pi * xs / w + phase)
    ys = np.arange(h)[:, None]
    # Vertical half-width grows with the slope so that the normal width stays constant.
    slope = np.gradient(centre_y)
    half = width / 2 * np.sqrt(1 + slope ** 2)
    mask = np.abs(ys - centre_y[None, :]) <= half[None, :]
    x_lo, x_hi = int(w * 0.12), int(w * 0.88)
    a = np.array([[x_lo, centre_y[x_lo]]], dtype=np.float32)
    b = np.array([[x_hi, centre_y[x_hi]]], dtype=np.float32)
    starts, targets = (b, a) if upstream_target else (a, b)
    return Layout(mask, um_per_px, starts=starts, targets=targets, name=f"{kind}_channel",
                  inlet=_edge_ports(mask, "left"), outlet=_edge_ports(mask, "right"))


PHOTO_GRAY_FRACTION = 0.05  # a mask has at most this share of pixels neither black nor white


def mask_problem(image: np.ndarray) -> str | None:
    """Why an image is not a black/white channel mask (None if it is one): a colour image
    (a segmentation overlay?) or one with more than ``PHOTO_GRAY_FRACTION`` of its pixels
    neither black nor white (a microscope photo). Boolean and 0/1 arrays are masks."""
    image = np.asarray(image)
    if image.dtype == bool or image.size == 0 or image.max() <= 1:
        return None
    if image.ndim == 3:
        colour = image[..., :3]
        if (colour != colour[..., :1]).any():
            return "a colour image (a segmentation overlay?), not a black/white mask"
        image = colour[..., 0]
    gray = 1.0 - float(np.isin(image, (0, 255)).mean())
    if gray > PHOTO_GRAY_FRACTION:
        return (f"{len(np.unique(image))} grey levels ({gray:.0%} of the pixels neither black "
                "nor white): a photo, not a channel mask")
    return None


def from_mask(path: str | Path | np.ndarray, um_per_px: float = 1.0,
              starts: np.ndarray | None = None, targets: np.ndarray | None = None,
              robot_radius_um: float = 15.0, inlet: str | None = None,
              outlet: str | None = None, max_side_px: int | None = 256,
              n_points: int = 64, seed: int = 0) -> Layout:
    """Load a user-drawn mask: PNG/JPG (free space white, >127), ``.npy`` or ``.npz``.

    ``.npz`` files written by :meth:`Layout.save` or ``microdreamer segment`` keep their
    scale, starts and targets. Otherwise starts and targets default to ``n_points``
    positions spread over the largest free region where the robot fits (the env then
    picks among them, or samples targets around the robot). ``max_side_px`` downsamples
    large masks for speed, adjusting ``um_per_px`` (None keeps the resolution).
    ``inlet``/``outlet`` name image edges (left/right/top/bottom) for flow.

    Warns (``UserWarning``) when the image is not black and white (:func:`mask_problem`):
    a photo given where a mask belongs (``microdreamer segment`` makes one).

    Raises:
        LayoutError: unreadable file, empty mask, no region large enough for the robot,
            or targets unreachable from the starts.
    """
    name = "mask"
    if isinstance(path, np.ndarray):
        raw = path
    else:
        p = Path(path)
        name = p.stem
        if not p.exists():
            raise LayoutError(f"mask file '{p}' does not exist")
        if p.suffix.lower() == ".npz":
            with np.load(p, allow_pickle=False) as data:
                if "mask" not in data:
                    raise LayoutError(f"'{p}' has no 'mask' array (found {list(data.keys())})")
                raw = data["mask"]
                um_per_px = float(data["um_per_px"]) if "um_per_px" in data else um_per_px
                if starts is None and "starts" in data and len(data["starts"]):
                    starts = data["starts"]
                if targets is None and "targets" in data and len(data["targets"]):
                    targets = data["targets"]
        elif p.suffix.lower() == ".npy":
            raw = np.load(p, allow_pickle=False)
        else:
            raw = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            if raw is None:
                raise LayoutError(f"cannot read '{p}' as an image: use a PNG/JPG/BMP/TIFF "
                                  "mask (free space white) or a .npy/.npz boolean array")
    raw = np.asarray(raw)
    if raw.ndim == 3:
        raw = raw.mean(axis=2)
    if raw.ndim != 2 or raw.size == 0:
        raise LayoutError(f"mask '{name}' must be a 2-D image, got shape {raw.shape}")
    problem = mask_problem(raw)
    if problem is not None:
        # Thresholding a photo at 127 gives a chip that has nothing to do with the channel.
        warnings.warn(f"mask '{name}' is {problem}; thresholding it at 127 will not find the "
                      "channel. Segment it first: microdreamer segment PHOTO -o layout.npz",
                      UserWarning, stacklevel=2)
    mask = raw > 127 if raw.dtype != bool and raw.max() > 1 else raw.astype(bool)
    if not mask.any():
        raise LayoutError(f"mask '{name}' has no free space: free channel must be white "
                          "(>127) or True; invert the image if the channel is drawn black")
    scale = 1.0
    if max_side_px is not None and max(mask.shape) > max_side_px:
        scale = max_side_px / max(mask.shape)
        new_size = (max(1, round(mask.shape[1] * scale)), max(1, round(mask.shape[0] * scale)))
        mask = cv2.resize(mask.astype(np.uint8) * 255, new_size,
                          interpolation=cv2.INTER_AREA) > 127
        um_per_px = um_per_px / scale
        starts = None if starts is None else np.asarray(starts, np.float32) * scale
        targets = None if targets is None else np.asarray(targets, np.float32) * scale
    radius_px = robot_radius_um / um_per_px
    probe = Layout(mask, um_per_px, starts=np.zeros((0, 2)), targets=np.zeros((0, 2)), name=name)
    if starts is None or targets is None:
        fits = probe.free_for(radius_px)
        if not fits.any():
            probe.starts = probe.targets = np.zeros((1, 2), np.float32)
            probe.validate(radius_px)  # raises the 'no region wide enough' error
        labels, n = probe.component_of(radius_px)
        sizes = np.bincount(labels.ravel(), minlength=n + 1)
        sizes[0] = 0
        ys, xs = np.nonzero(labels == int(sizes.argmax()))
        rng = np.random.default_rng(seed)
        pick = rng.choice(len(xs), size=min(n_points, len(xs)), replace=False)
        points = np.stack([xs[pick], ys[pick]], axis=1).astype(np.float32)
        starts = points if starts is None else starts
        targets = points if targets is None else targets
    layout = Layout(mask, um_per_px, starts=starts, targets=targets, name=name,
                    inlet=None if inlet is None else _edge_ports(mask, inlet),
                    outlet=None if outlet is None else _edge_ports(mask, outlet))
    return layout.validate(radius_px)


GENERATORS = {"maze": maze, "vascular": vascular, "racetrack": racetrack,
              "aneurysm": aneurysm, "channel": channel}
