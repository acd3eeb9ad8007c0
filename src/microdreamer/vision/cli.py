"""Command-line front ends of the imaging pipeline: ``segment`` and ``track``.

``microdreamer segment PHOTO -o layout.npz --preview preview.png [--mask mask.png]
[--point X,Y ...] [--um-per-px F] [--backend classical|sam --checkpoint FILE]``

``microdreamer track VIDEO --csv track.csv --overlay overlay.mp4 [--layout layout.npz]
[--target X,Y]``: VIDEO is any file OpenCV reads (mp4, avi) or a folder of images.

Also runnable as ``python -m microdreamer.vision.cli segment|track ...``.

Exit status: 0 done; 2 bad input (a missing or unreadable photo, video or layout, a photo
with no channel structure), with one ``error: ...`` line and nothing written; 1 ``track``
found the robot in no frame. When ``segment`` without ``--point`` finds several regions
that could equally be the channel (a full camera frame, two chips), it exits 2 with one
``error:`` line listing them and how to pick one with ``--point``; only ``--preview`` is
written then, with the candidates outlined and numbered. ``track`` writes ``--csv`` and
``--overlay`` only when it succeeds (through temp files), so an existing file is never
emptied or half-written.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import os
import sys
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

_IMAGE_EXT = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}


def _point(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected X,Y (pixels), got '{text}'") from e
    return x, y


def _fail(msg: str) -> int:
    print(f"error: {msg}", file=sys.stderr)
    return 2


# ====================================================================== segment


def segment_parser() -> argparse.ArgumentParser:
    """Argument parser of ``segment``."""
    p = argparse.ArgumentParser(prog="microdreamer segment",
                                description="Segment a microscope photo of a chip into "
                                            "channel and walls; write a layout.")
    p.add_argument("photo", help="microscope photo (PNG, JPG, TIFF ...)")
    p.add_argument("-o", "--output", default="layout.npz", help="layout file (.npz)")
    p.add_argument("--preview", help="PNG showing the photo with the channel tinted")
    p.add_argument("--mask", help="PNG of the mask at the photo's size (free space white)")
    p.add_argument("--point", type=_point, action="append", default=[], metavar="X,Y",
                   help="a point inside the channel (photo px); repeat for several regions")
    p.add_argument("--um-per-px", type=float, default=1.0, help="scale of the photo")
    p.add_argument("--backend", choices=("classical", "sam"), default="classical")
    p.add_argument("--checkpoint", help="SAM checkpoint file (backend sam)")
    p.add_argument("--sam-model", default=None, help="vit_h / vit_l / vit_b (default: "
                                                       "from the checkpoint name)")
    return p


def segment_main(argv: list[str] | None = None) -> int:
    """Run ``segment``; returns the exit status (0 ok, 2 bad input)."""
    from microdreamer.vision.segment import AmbiguousChannelError, SegmentationError, segment

    args = segment_parser().parse_args(argv)
    path = Path(args.photo)
    if not path.is_file():
        return _fail(f"photo '{path}' does not exist")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        return _fail(f"cannot read '{path}' as an image (PNG, JPG, BMP, TIFF)")
    if not (args.um_per_px > 0):
        return _fail(f"--um-per-px must be > 0, got {args.um_per_px}")
    points = np.array(args.point, np.float32) if args.point else None
    try:
        kw = {}
        if args.backend == "sam" and args.sam_model:
            kw["model_type"] = args.sam_model
        seg = segment(image, points=points, backend=args.backend,
                      checkpoint=args.checkpoint, **kw)
        layout = seg.to_layout(args.um_per_px, name=path.stem)
    except AmbiguousChannelError as e:
        # The user picks the channel from the preview: write it, but no layout.
        if not args.preview:
            return _fail(f"{e} (add --preview PATH to see the candidates numbered)")
        try:
            wrote = cv2.imwrite(args.preview, candidates_image(image, e.labels, e.candidates))
        except cv2.error:  # an extension OpenCV cannot encode
            wrote = False
        if not wrote:
            return _fail(f"{e} (could not write the preview {args.preview})")
        return _fail(f"{e}; {args.preview} shows the candidates numbered")
    except (SegmentationError, ValueError) as e:
        return _fail(str(e))
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    layout.save(out)
    if args.mask:
        cv2.imwrite(args.mask, seg.mask.astype(np.uint8) * 255)
    if args.preview:
        cv2.imwrite(args.preview, preview_image(image, seg.mask, seg.points))
    frac = float(seg.mask.mean())
    print(f"{path.name}: channel {frac:.1%} of {image.shape[1]}x{image.shape[0]} px "
          f"({seg.backend}), wrote {out}")
    return 0


def preview_image(image: np.ndarray, mask: np.ndarray, points: np.ndarray | None = None
                  ) -> np.ndarray:
    """The photo with the channel tinted green, its outline and the prompts drawn."""
    base = image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    tint = base.copy()
    tint[mask] = (0.55 * tint[mask] + 0.45 * np.array([60, 200, 60])).astype(np.uint8)
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_LIST,
                                   cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(tint, contours, -1, (0, 160, 255), 1)
    for x, y in (points if points is not None else []):
        cv2.drawMarker(tint, (int(x), int(y)), (255, 0, 255), cv2.MARKER_CROSS, 12, 2)
    return tint


_COLOURS = [(0, 0, 255), (255, 128, 0), (0, 200, 255), (255, 0, 255), (0, 255, 0),
            (255, 255, 0)]  # BGR


def candidates_image(image: np.ndarray, labels: np.ndarray, candidates: list) -> np.ndarray:
    """The photo with each candidate region (``ChannelCandidate``s over ``labels``)
    tinted, outlined and numbered #1, #2 ... at its suggested ``--point``."""
    base = image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    out = np.ascontiguousarray(base[..., :3]).copy()
    h, w = out.shape[:2]
    line = max(2, min(h, w) // 300)
    font = max(0.6, min(h, w) / 500)
    for i, c in enumerate(candidates, 1):
        colour = _COLOURS[(i - 1) % len(_COLOURS)]
        region = labels == c.label
        out[region] = (0.7 * out[region] + 0.3 * np.array(colour)).astype(np.uint8)
        contours, _ = cv2.findContours(region.astype(np.uint8), cv2.RETR_LIST,
                                       cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, contours, -1, colour, line)
        x, y = c.point
        cv2.drawMarker(out, (x, y), colour, cv2.MARKER_CROSS, 6 * line, line)
        # A dark halo under the number keeps it legible on a bright or dark field.
        for col, extra in (((0, 0, 0), 2 * line), (colour, 0)):
            cv2.putText(out, f"#{i}", (x + 3 * line, y - 3 * line), cv2.FONT_HERSHEY_SIMPLEX,
                        font, col, line + extra, cv2.LINE_AA)
    return out


# ====================================================================== track


def read_frames(source: str | Path) -> Iterator[np.ndarray | None]:
    """Frames of a video file or of a folder of images (sorted by name).

    Unreadable images in a folder yield None (the tracker reports them lost).
    Raises ValueError for a missing or unreadable source.
    """
    src = Path(source)
    if src.is_dir():
        files = sorted(p for p in src.iterdir() if p.suffix.lower() in _IMAGE_EXT)
        if not files:
            raise ValueError(f"folder '{src}' holds no image files ({sorted(_IMAGE_EXT)})")
        for f in files:
            yield cv2.imread(str(f), cv2.IMREAD_COLOR)
        return
    if not src.is_file():
        raise ValueError(f"video '{src}' does not exist")
    cap = cv2.VideoCapture(str(src))
    if not cap.isOpened():
        raise ValueError(f"OpenCV cannot open '{src}' as a video (mp4, avi ...) ")
    try:
        ok, frame = cap.read()
        if not ok:
            raise ValueError(f"'{src}' holds no readable frame")
        while ok:
            yield frame
            ok, frame = cap.read()
    finally:
        cap.release()


def track_parser() -> argparse.ArgumentParser:
    """Argument parser of ``track``."""
    p = argparse.ArgumentParser(prog="microdreamer track",
                                description="Track the microrobot through a video; write "
                                            "positions and an annotated video.")
    p.add_argument("video", help="video file (mp4, avi ...) or folder of images")
    p.add_argument("--csv", default="track.csv", help="positions per frame")
    p.add_argument("--overlay", help="annotated video (mp4 or avi)")
    p.add_argument("--layout", help="layout .npz of the chip spanning the whole frame "
                                    "(rejects clusters outside the channel)")
    p.add_argument("--target", type=_point, metavar="X,Y", help="target (video px), drawn red")
    p.add_argument("--area-threshold", type=float, default=40.0,
                   help="smallest cluster area (px) taken for the robot")
    p.add_argument("--fps", type=float, default=0.0, help="overlay fps (default: source's)")
    return p


def read_layout_mask(path: str | Path) -> np.ndarray:
    """The bool free-space mask of a layout ``.npz`` (``microdreamer segment``'s output).

    Raises ValueError with one plain sentence for a missing, damaged, truncated or
    foreign file; nothing in it is ever unpickled.
    """
    import zipfile

    p = Path(path)
    fix = "write one with `microdreamer segment PHOTO -o layout.npz`"
    if not p.is_file():
        raise ValueError(f"layout '{p}' does not exist")
    if not zipfile.is_zipfile(p):
        raise ValueError(f"layout '{p}' is not a layout .npz (not a complete zip archive: "
                         f"truncated, damaged or another format); {fix}")
    try:
        with np.load(p, allow_pickle=False) as data:
            if "mask" not in data.files:
                raise KeyError(data.files)
            mask = np.asarray(data["mask"])
    except KeyError as e:
        raise ValueError(f"layout '{p}' holds no 'mask' array (has {e.args[0]}); {fix}"
                         ) from None
    except Exception as e:  # noqa: BLE001 - a damaged member, an object array, ...
        why = ("it holds Python objects, which are never unpickled"
               if "pickle" in str(e) else f"{type(e).__name__}")
        raise ValueError(f"layout '{p}' is damaged ({why}); {fix}") from None
    if mask.ndim != 2 or mask.size == 0 or mask.dtype.kind not in "biuf":
        raise ValueError(f"layout '{p}': its mask is a {mask.dtype} array of shape "
                         f"{mask.shape}, not a 2-D image; {fix}")
    mask = mask.astype(bool) if mask.dtype == bool or mask.max() <= 1 else mask > 127
    if not mask.any():
        raise ValueError(f"layout '{p}': its mask has no free channel (all wall); {fix}")
    return mask


def _tmp_beside(path: Path) -> Path:
    """A temp file next to ``path`` with its suffix (OpenCV picks the codec by it)."""
    return path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")


def track_main(argv: list[str] | None = None) -> int:
    """Run ``track``; returns the exit status (0 ok, 1 the robot was never found, 2 bad
    input). ``--csv`` and ``--overlay`` are written to temp files and renamed into place
    only when the command succeeds: an existing file is never emptied or lost."""
    from microdreamer.vision.detect import Detector, DetectorConfig
    from microdreamer.vision.track import RobotTracker, Status

    args = track_parser().parse_args(argv)
    if not args.area_threshold > 0:
        return _fail(f"--area-threshold must be > 0 px, got {args.area_threshold}")
    if not args.fps >= 0:
        return _fail(f"--fps must be >= 0, got {args.fps}")
    free = None
    if args.layout:
        try:
            free = read_layout_mask(args.layout)
        except ValueError as e:
            return _fail(str(e))
    frames = read_frames(args.video)
    try:
        first = next(frames)  # the video is checked before any output is touched
    except ValueError as e:
        return _fail(str(e))
    fps = args.fps
    if not fps and not Path(args.video).is_dir():
        cap = cv2.VideoCapture(str(args.video))
        fps = cap.get(cv2.CAP_PROP_FPS) if cap.isOpened() else 0.0
        cap.release()
    fps = fps if fps and fps > 0 else 25.0
    csv_path = Path(args.csv)
    overlay = Path(args.overlay) if args.overlay else None
    for out_path, flag in ((csv_path, "--csv"), (overlay, "--overlay")):
        if out_path is not None and out_path.is_dir():
            return _fail(f"{flag} {out_path} is a folder: give a file name")
    tracker: RobotTracker | None = None
    writer = None
    counts: dict[str, int] = {}
    n = found = 0
    ms = []
    csv_path.parent.mkdir(parents=True, exist_ok=True)
    tmp_csv = _tmp_beside(csv_path)
    tmp_overlay = _tmp_beside(overlay) if overlay else None
    ok = False
    try:
        with open(tmp_csv, "w", newline="") as fh:
            out = csv.writer(fh)
            out.writerow(["frame", "x", "y", "status", "bbox_x", "bbox_y", "bbox_w", "bbox_h",
                          "area", "ms"])
            for frame in itertools.chain([first], frames):
                if tracker is None:
                    mask = None
                    if free is not None and frame is not None:
                        h, w = frame.shape[:2]
                        mask = cv2.resize(free.astype(np.uint8), (w, h),
                                          interpolation=cv2.INTER_NEAREST) > 0
                    tracker = RobotTracker(Detector(DetectorConfig(
                        area_threshold=args.area_threshold), mask))
                res = tracker.update(frame)
                counts[str(res.status)] = counts.get(str(res.status), 0) + 1
                found += res.center is not None
                ms.append(res.ms)
                x, y = ("", "") if res.center is None else (f"{res.center[0]:.2f}",
                                                            f"{res.center[1]:.2f}")
                bb = res.bbox or ("", "", "", "")
                out.writerow([n, x, y, str(res.status), *bb, f"{res.area:.0f}",
                              f"{res.ms:.2f}"])
                if tmp_overlay is not None and frame is not None:
                    img = overlay_frame(frame, res, args.target)
                    if writer is None:
                        writer = _open_writer(str(tmp_overlay), fps, img.shape[1],
                                              img.shape[0])
                    if (img.shape[1], img.shape[0]) == writer[1]:
                        writer[0].write(img)
                n += 1
        ok = True
    except ValueError as e:
        return _fail(str(e).replace(str(tmp_overlay), str(overlay)))
    finally:
        if writer is not None:
            writer[0].release()
        if not (ok and found):
            for tmp in (tmp_csv, tmp_overlay):
                if tmp is not None:
                    tmp.unlink(missing_ok=True)
    summary = (f"{n} frames: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))
               + f"; {np.mean(ms) if ms else 0:.1f} ms/frame")
    if not found:
        print(f"error: the robot was not found in any of the {n} frames ({summary}): check "
              f"--area-threshold ({args.area_threshold:g} px: the smallest cluster taken for "
              "the robot)" + (" and --layout" if args.layout else "")
              + f"; {csv_path} was not written", file=sys.stderr)
        return 1
    os.replace(tmp_csv, csv_path)
    if tmp_overlay is not None and tmp_overlay.exists():
        os.replace(tmp_overlay, overlay)
    lost = counts.get(str(Status.LOST), 0)
    print(f"{summary}; wrote {csv_path}" + (f" and {overlay}" if overlay else "")
          + (f" (lost in {lost} of {n} frames)" if lost else ""))
    return 0


def _open_writer(path: str, fps: float, w: int, h: int):
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fourcc = cv2.VideoWriter_fourcc(*("mp4v" if path.lower().endswith(".mp4") else "MJPG"))
    writer = cv2.VideoWriter(path, fourcc, fps, (w, h))
    if not writer.isOpened():
        raise ValueError(f"cannot write the overlay video '{path}' (try .avi)")
    return writer, (w, h)


def overlay_frame(frame: np.ndarray, res, target: tuple[float, float] | None) -> np.ndarray:
    """The frame with the robot box (blue), the target (red) and the status text."""
    img = frame if frame.ndim == 3 else cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
    img = np.ascontiguousarray(img[..., :3]).copy()
    if res.bbox is not None:
        x, y, w, h = res.bbox
        cv2.rectangle(img, (x, y), (x + w, y + h), (255, 0, 0), 2)
        cv2.circle(img, (int(round(res.center[0])), int(round(res.center[1]))), 2,
                   (255, 0, 0), -1)
    if target is not None:
        cv2.circle(img, (int(target[0]), int(target[1])), 6, (0, 0, 255), 2)
    color = (0, 160, 0) if res.center is not None else (0, 0, 255)
    cv2.putText(img, str(res.status), (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, color, 2)
    return img


def main(argv: list[str] | None = None) -> int:
    """``python -m microdreamer.vision.cli segment|track ...``."""
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] not in ("segment", "track"):
        print("usage: python -m microdreamer.vision.cli {segment,track} ...", file=sys.stderr)
        return 2
    return segment_main(argv[1:]) if argv[0] == "segment" else track_main(argv[1:])


if __name__ == "__main__":
    raise SystemExit(main())
