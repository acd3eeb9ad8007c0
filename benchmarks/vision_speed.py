"""Per-frame time of the imaging pipeline (tracking + detection + observation).

`Pipeline.process` on pre-rendered synthetic microscope frames (a robot moving through
the racetrack chip, one abrupt jump per 100 frames so re-detection is included), with
OpenCV limited to one thread (one core). Headline: frames per second at 640x480 and
1280x1024 (mean over all frames; the p95 frame time is in the detail).
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from microdreamer import layouts
from microdreamer.microscope import MicroscopeRenderer, VideoSpec, synthetic_video
from microdreamer.vision import Calibration, Pipeline

try:
    from common import parser, write_result
except ImportError:  # run as a module
    from benchmarks.common import parser, write_result


def measure(size: tuple[int, int], n_frames: int, repeats: int) -> dict:
    lay = layouts.racetrack()
    spec = VideoSpec(n_frames=n_frames, frame_size=size, jump_frames=(n_frames // 2,), seed=7)
    ren = MicroscopeRenderer(lay, size, spec.style, seed=7)
    frames = [cv2.cvtColor(f, cv2.COLOR_GRAY2BGR) for f, _ in synthetic_video(lay, spec)]
    cal = Calibration(um_per_px=lay.um_per_px / ren.scale, crop=ren.calibration_crop())
    times, stages = [], {"track": [], "view": [], "clean": []}
    for _ in range(repeats):
        pipe = Pipeline(lay, cal, target_xy=lay.targets[0])
        for f in frames:
            t0 = time.perf_counter()
            obs = pipe.process(f)
            times.append((time.perf_counter() - t0) * 1e3)
            for k in stages:
                stages[k].append(obs.timing_ms[k])
    # Full-frame re-detection alone (what a lost frame costs).
    det = pipe.tracker.detector
    gray = cv2.cvtColor(frames[0], cv2.COLOR_BGR2GRAY)
    t0 = time.perf_counter()
    for _ in range(20):
        det.detect(gray)
    redetect = (time.perf_counter() - t0) / 20 * 1e3
    t = np.array(times)
    return {"size": list(size), "frames": len(t), "ms_mean": float(t.mean()),
            "ms_median": float(np.median(t)), "ms_p95": float(np.percentile(t, 95)),
            "fps": float(1e3 / t.mean()), "stage_ms_mean": {k: float(np.mean(v))
                                                         for k, v in stages.items()},
            "redetect_full_frame_ms": redetect, "times_ms": t.tolist()}


def main() -> None:
    args = parser("vision_speed", __doc__.splitlines()[0]).parse_args()
    started = time.time()
    cv2.setNumThreads(1)
    n, reps = (60, 1) if args.quick else (200, 3)
    res = {}
    for size in ((640, 480), (1280, 1024)):
        r = measure(size, n, reps)
        res[f"{size[0]}x{size[1]}"] = r
        print(f"{size[0]}x{size[1]}: {r['fps']:.0f} frames/s (mean {r['ms_mean']:.2f} ms, "
              f"p95 {r['ms_p95']:.2f} ms; stages {r['stage_ms_mean']}; full re-detection "
              f"{r['redetect_full_frame_ms']:.2f} ms)")
    headline = {"fps_640x480": round(res["640x480"]["fps"], 1),
                "fps_1280x1024": round(res["1280x1024"]["fps"], 1)}
    detail = {k: {kk: vv for kk, vv in v.items() if kk != "times_ms"} for k, v in res.items()}
    detail["opencv_threads"] = cv2.getNumThreads()
    detail["note"] = ("one OpenCV thread; the machine is shared, so the p95 includes "
                      "scheduling noise")
    path = write_result("vision_speed", args, headline, detail, started)
    figure(res, path.with_suffix(".png"))


def figure(res: dict, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for k, v in res.items():
        ax.hist(v["times_ms"], bins=60, alpha=0.6, label=f"{k}: {v['fps']:.0f} fps")
    ax.axvline(10.0, color="r", ls="--", label="100 fps budget")
    ax.set_xlabel("Pipeline.process time per frame (ms, one core)")
    ax.set_ylabel("frames")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
