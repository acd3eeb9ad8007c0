"""Segmentation accuracy: synthetic chips of every layout type and the real photo.

IoU of the classical backend's free-space mask against the truth: synthetic chip
images from the microscope renderer (outline and filled-wall styles, clean and noisy,
with a crosshair) for every layout generator, no prompt (the documented rule); and the
lab's real racetrack photo against the lab's own segmentation (Segment Anything +
closing), with no prompt and with one point in the channel.
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from microdreamer import layouts
from microdreamer.microscope import FILLED, MicroscopeRenderer, MicroscopeStyle
from microdreamer.vision import iou, segment_classical

try:
    from common import parser, write_result
except ImportError:  # run as a module
    from benchmarks.common import parser, write_result

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "chips"
LAYOUTS = {
    "maze": lambda s: layouts.maze(cells=4 + s % 3, seed=s),
    "vascular": lambda s: layouts.vascular(depth=2 + s % 3, seed=s),
    "racetrack": lambda s: layouts.racetrack(seed=s),
    "aneurysm": lambda s: layouts.aneurysm(seed=s),
    "straight_channel": lambda s: layouts.channel("straight", seed=s),
    "curved_channel": lambda s: layouts.channel("curved", seed=s),
}
STYLES = {
    "outline": MicroscopeStyle(),
    "outline_noisy": MicroscopeStyle(noise_sigma=10, blur_sigma=1.5, illumination=0.4,
                                     crosshair=True, n_debris=100),
    "filled": FILLED,
    "filled_noisy": MicroscopeStyle(walls="filled", wall_level=85.0, noise_sigma=10,
                                    blur_sigma=1.5, illumination=0.4),
}


def main() -> None:
    args = parser("segmentation", __doc__.splitlines()[0]).parse_args()
    started = time.time()
    cv2.setNumThreads(1)
    seeds = [0] if args.quick else [0, 1, 2]
    sizes = [(640, 480)] if args.quick else [(640, 480), (400, 400)]
    rows = []
    for name, gen in LAYOUTS.items():
        for sname, style in STYLES.items():
            for seed in seeds:
                for size in sizes:
                    ren = MicroscopeRenderer(gen(seed), size, style, seed=seed)
                    image, truth = ren.chip_image(seed)
                    t0 = time.perf_counter()
                    seg = segment_classical(image)
                    dt = time.perf_counter() - t0
                    rows.append({"layout": name, "style": sname, "seed": seed,
                                 "size": list(size), "iou": iou(seg.mask, truth), "s": dt})
        worst = min(r["iou"] for r in rows if r["layout"] == name)
        print(f"{name:17s} min IoU {worst:.4f}")
    photo = {}
    if (DATA / "default_mask_racetrack.png").exists():
        image = cv2.imread(str(DATA / "default_mask_racetrack.png"))
        truth = cv2.imread(str(DATA / "default_mask_racetrack_segmented.png"),
                           cv2.IMREAD_GRAYSCALE) > 127
        t0 = time.perf_counter()
        seg = segment_classical(image)
        photo = {"iou_no_prompt": iou(seg.mask, truth), "s": time.perf_counter() - t0,
                 "iou_point_100_300": iou(segment_classical(image, points=[[100, 300]]).mask,
                                          truth),
                 "false_pos_px": int((seg.mask & ~truth).sum()),
                 "false_neg_px": int((~seg.mask & truth).sum()), "truth_px": int(truth.sum()),
                 "note": "the lab's truth excludes the inlet/outlet stubs at the corners and "
                         "ends ~2 px inside the outline; the classical mask cuts narrow "
                         "ports at the image edge and splits the outline on its centre line"}
        print(f"racetrack photo IoU {photo['iou_no_prompt']:.4f}")
    headline = {"min_iou_synthetic": round(min(r["iou"] for r in rows), 4),
                "racetrack_photo_iou": round(photo["iou_no_prompt"], 4) if photo else None}
    detail = {"synthetic": rows, "photo": photo,
              "mean_iou_synthetic": float(np.mean([r["iou"] for r in rows])),
              "mean_s_per_image": float(np.mean([r["s"] for r in rows])),
              "opencv_threads": cv2.getNumThreads()}
    path = write_result("segmentation", args, headline, detail, started)
    figure(rows, photo, path.with_suffix(".png"))


def figure(rows: list[dict], photo: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(12, 4.5), gridspec_kw={"width_ratios": [1.6, 1]})
    names = list(LAYOUTS)
    width = 0.8 / len(STYLES)
    for k, s in enumerate(STYLES):
        vals = [min(r["iou"] for r in rows if r["layout"] == n and r["style"] == s)
                for n in names]
        ax[0].bar(np.arange(len(names)) + k * width, vals, width, label=s)
    ax[0].axhline(0.95, color="r", ls="--", label="target 0.95")
    ax[0].set_xticks(np.arange(len(names)) + 0.4 - width / 2, names, rotation=20, fontsize=8)
    ax[0].set_ylim(0.9, 1.0)
    ax[0].set_ylabel("min IoU (free space)")
    ax[0].legend(fontsize=7, loc="lower right")
    ax[0].set_title("synthetic chips, classical backend, no prompt")
    if photo:
        image = cv2.imread(str(DATA / "default_mask_racetrack.png"))
        truth = cv2.imread(str(DATA / "default_mask_racetrack_segmented.png"),
                           cv2.IMREAD_GRAYSCALE) > 127
        mask = segment_classical(image).mask
        vis = cv2.cvtColor(image, cv2.COLOR_BGR2RGB).astype(np.float32)
        vis[mask & truth] = 0.6 * vis[mask & truth] + 0.4 * np.array([60, 200, 60])
        vis[mask & ~truth] = [255, 140, 0]
        vis[~mask & truth] = [200, 0, 200]
        ax[1].imshow(vis.astype(np.uint8))
        ax[1].set_title(f"real racetrack photo: IoU {photo['iou_no_prompt']:.3f}\n"
                        "green agree, orange extra, magenta missed", fontsize=9)
        ax[1].axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
