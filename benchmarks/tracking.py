"""Tracking accuracy on synthetic microscope videos with ground truth.

Videos from the microscope-frame renderer (`microdreamer.microscope`) at several
noise / blur / illumination levels, outline and filled-wall chips, with abrupt jumps and
occlusions that force re-detection. Headline: median and 95th-percentile position error
(px, frame pixels, over frames where the robot is visible and tracked), the fraction of
visible frames tracked, and the worst number of frames to re-acquire after a jump or the
end of an occlusion (0 = re-acquired in the very frame).
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from microdreamer import layouts
from microdreamer.microscope import (
    FILLED,
    MicroscopeRenderer,
    MicroscopeStyle,
    VideoSpec,
    synthetic_video,
)
from microdreamer.vision import Detector, RobotTracker

try:
    from common import parser, write_result
except ImportError:  # run as a module
    from benchmarks.common import parser, write_result

CONDITIONS = {
    "clean": MicroscopeStyle(noise_sigma=2.0, blur_sigma=0.5, illumination=0.05),
    "default": MicroscopeStyle(),
    "noisy": MicroscopeStyle(noise_sigma=10.0, blur_sigma=1.5, illumination=0.3),
    "harsh": MicroscopeStyle(noise_sigma=16.0, blur_sigma=2.5, illumination=0.5,
                             crosshair=True, n_debris=120, n_small_bubbles=8),
    "filled": FILLED,
}
LAYOUTS = {"racetrack": layouts.racetrack, "maze": layouts.maze, "vascular": layouts.vascular}
GOOD_PX = 4.0


def run(layout_name: str, cond: str, n_frames: int, seed: int) -> dict:
    lay = LAYOUTS[layout_name]()
    step = max(20, n_frames // 4)
    jumps = tuple(range(step, n_frames, step))
    occl = tuple((j + step // 2, 8) for j in jumps[:-1])
    spec = VideoSpec(n_frames=n_frames, frame_size=(640, 480), jump_frames=jumps,
                     occlusion=occl, style=CONDITIONS[cond], seed=seed)
    ren = MicroscopeRenderer(lay, spec.frame_size, spec.style, seed=seed)
    tracker = RobotTracker(Detector(free_mask=ren.free))
    err, visible, tracked, ms, statuses = [], [], [], [], []
    for frame, truth in synthetic_video(lay, spec):
        r = tracker.update(frame)
        ms.append(r.ms)
        statuses.append(str(r.status))
        visible.append(truth.visible)
        ok = r.center is not None
        tracked.append(ok)
        e = float(np.hypot(*(r.center - truth.center))) if ok else np.inf
        err.append(e)
    err_a = np.array(err)
    vis = np.array(visible)
    good = vis & np.isfinite(err_a)
    events = list(jumps) + [a + n for a, n in occl]
    reacq = []
    for ev in events:
        k = next((t for t in range(ev, n_frames) if vis[t] and err_a[t] < GOOD_PX), None)
        reacq.append(None if k is None else k - ev)
    false_pos = int(np.sum(~vis & np.array(tracked)))
    return {"layout": layout_name, "condition": cond, "frames": n_frames,
            "errors": err_a[good].tolist(), "tracked_frac": float(good.sum() / vis.sum()),
            "reacquire_frames": reacq, "false_positive_frames_occluded": false_pos,
            "ms_mean": float(np.mean(ms)), "ms_p95": float(np.percentile(ms, 95)),
            "status_counts": {s: statuses.count(s) for s in set(statuses)}}


def main() -> None:
    args = parser("tracking", __doc__.splitlines()[0]).parse_args()
    started = time.time()
    cv2.setNumThreads(1)
    n_frames = 60 if args.quick else 300
    layouts_ = ["racetrack"] if args.quick else list(LAYOUTS)
    conds = ["default", "harsh"] if args.quick else list(CONDITIONS)
    runs = []
    for i, lay in enumerate(layouts_):
        for j, cond in enumerate(conds):
            r = run(lay, cond, n_frames, seed=10 * i + j)
            e = np.array(r["errors"])
            print(f"{lay:10s} {cond:8s} median {np.median(e):.2f} p95 "
                  f"{np.percentile(e, 95):.2f} px tracked {r['tracked_frac']:.3f} "
                  f"reacquire {r['reacquire_frames']} {r['ms_mean']:.1f} ms/frame")
            runs.append(r)
    all_err = np.concatenate([r["errors"] for r in runs])
    reacq = [k for r in runs for k in r["reacquire_frames"]]
    worst = max((k for k in reacq if k is not None), default=None)
    headline = {
        "median_err_px": round(float(np.median(all_err)), 3),
        "p95_err_px": round(float(np.percentile(all_err, 95)), 3),
        "tracked_frac": round(float(np.mean([r["tracked_frac"] for r in runs])), 4),
        "frames_to_reacquire": worst if None not in reacq else None,
    }
    summary = [{k: v for k, v in r.items() if k != "errors"} |
               {"median_err_px": float(np.median(r["errors"])),
                "p95_err_px": float(np.percentile(r["errors"], 95))} for r in runs]
    detail = {"runs": summary, "frame_size": [640, 480], "good_px": GOOD_PX,
              "conditions": {k: vars(v) for k, v in CONDITIONS.items()},
              "reacquire_mean": float(np.mean([k for k in reacq if k is not None])),
              "opencv_threads": cv2.getNumThreads()}
    path = write_result("tracking", args, headline, detail, started)
    figure(runs, path.with_suffix(".png"))


def figure(runs: list[dict], path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    labels = [f"{r['layout']}\n{r['condition']}" for r in runs]
    ax[0].boxplot([r["errors"] for r in runs], showfliers=False)
    ax[0].set_xticks(range(1, len(runs) + 1), labels, rotation=90, fontsize=7)
    ax[0].axhline(1.5, color="g", ls="--", label="median target 1.5 px")
    ax[0].axhline(4.0, color="r", ls="--", label="p95 target 4 px")
    ax[0].set_ylabel("position error (frame px)")
    ax[0].legend(fontsize=7)
    ax[1].bar(range(len(runs)), [r["tracked_frac"] for r in runs])
    ax[1].set_xticks(range(len(runs)), labels, rotation=90, fontsize=7)
    ax[1].set_ylim(0.8, 1.0)
    ax[1].set_ylabel("fraction of visible frames tracked")
    fig.suptitle("CSRT + detection tracking on synthetic 640x480 videos (jumps, occlusions)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
