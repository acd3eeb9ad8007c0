"""Calibrate the swarm simulator to the lab's bench sessions and check it session by session.

Usage::

    python benchmarks/calibration.py [--logs PATH ...] [--chip MASK] [--quick] [--no-fit]
                                     [--out FILE]

The method lives in :mod:`microdreamer.calibration`; this script orchestrates and prints.
Each CSV file is one bench session (``--logs`` takes files and folders; default: the three
runs of 2024-04-24 in ``../shared/data/bench-logs`` and ``bench-logs-validation``).

1. Each session's own statistics (:func:`~microdreamer.calibration.session_summary`).
2. In-sample: the shared physics and each session's factors fitted on all sessions
   (:func:`~microdreamer.calibration.fit_shared`); errors pooled over the sessions, each
   replayed with its factors, under the headline names of the earlier benchmark
   (``displacement_median_rel_err`` is the smoothed median's, ``..._raw_rel_err`` the
   plain one's), and per session.
3. Which factors explain the differences (:func:`~microdreamer.calibration.explain_sessions`,
   on top of the package's default physics: the factors domain randomisation draws).
4. Leave-one-session-out (:func:`~microdreamer.calibration.heldout_check`): shared physics
   fitted on the other sessions from a start that has seen no log
   (:func:`~microdreamer.calibration.uninformed_physics`: the defaults are fitted on every
   session, the held-out one too), the held-out session's factors on its first 20%, errors
   on its remaining 80%. Headline ``heldout_worst_median_rel_err``,
   ``heldout_worst_p90_rel_err``, ``heldout_worst_drift_rel_err``: the worst held-out
   session's (target < 0.20 each).
5. The lab's kinematic simulator (``lab_sim``) and the current defaults for comparison;
   a PNG and ``benchmarks/results/calibration.json``.

``--no-fit`` evaluates the current defaults only (no fits, no held-out check).
"""

from __future__ import annotations

import functools
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from common import LAB_CHIP, LAB_SESSIONS, out_path, parser, write_result  # noqa: E402

from microdreamer import calibration as cal  # noqa: E402
from microdreamer.physics import BENCH_DIRECTIONS, PhysicsConfig, Randomization  # noqa: E402
from microdreamer.progress import StepProgress  # noqa: E402

DEFAULT_LOGS, DEFAULT_CHIP = LAB_SESSIONS, LAB_CHIP
NAME = "calibration"
TARGET_INSAMPLE = 0.15
TARGET_HELDOUT = 0.20
HEADFRACTION = 0.2
FACTORS = cal.DEFAULT_FACTORS
LAWS = cal.DRIVE_LAW_GRID  # searched on the fitted sessions only, in every fit
HELDOUT_KEYS = ("heldout_worst_median_rel_err", "heldout_worst_p90_rel_err",
                "heldout_worst_drift_rel_err")
INSAMPLE_KEYS = ("displacement_median_rel_err", "displacement_p90_rel_err", "drift_rel_err")


def headline_of(e: dict) -> dict:
    """In-sample headline: the smoothed median's error (the plain median of integer-pixel
    moves sits on a knife edge), the plain p90's and the drift's; the plain median's and the
    open-channel drift's beside them."""
    return {"displacement_median_rel_err": round(e["displacement_median_interp_rel_err"], 4),
            "displacement_p90_rel_err": round(e["displacement_p90_rel_err"], 4),
            "drift_rel_err": round(e["drift_rel_err"], 4),
            "displacement_median_raw_rel_err": round(e["displacement_median_rel_err"], 4),
            "drift_open_rel_err": round(e.get("drift_open_rel_err", float("nan")), 4)}


def _short(e: dict) -> dict:
    return {"median": e["displacement_median_interp_rel_err"],
            "p90": e["displacement_p90_rel_err"], "drift": e["drift_rel_err"],
            "zero_frac": e["zero_frac_err"]}


def plot(per_session: dict, path: Path) -> None:
    """Per session: displacement CDF (real, calibrated, defaults) and drift vectors."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(per_session)
    fig, ax = plt.subplots(2, n, figsize=(5 * n, 9), squeeze=False)
    colours = {"real": "k", "calibrated": "tab:blue", "defaults": "tab:orange",
               "held-out prediction": "tab:green"}
    for j, (name, st) in enumerate(per_session.items()):
        a = ax[0, j]
        for label, s in st.items():
            cdf = s["displacement"]["cdf"]
            a.plot([float(k) for k in cdf], list(cdf.values()), "o-", color=colours.get(label),
                   label=label)
        a.set(xscale="symlog", xlabel="per-frame displacement (px)", ylabel="CDF",
              title=name)
        a.legend(fontsize=8)
        a = ax[1, j]
        for label, s in st.items():
            d = np.nan_to_num(s["drift"])
            a.quiver(BENCH_DIRECTIONS[:, 0] * 6, BENCH_DIRECTIONS[:, 1] * 6, d[:, 0], d[:, 1],
                     angles="xy", scale_units="xy", scale=1, color=colours.get(label),
                     label=label, width=0.006)
        a.set(xlim=(-14, 14), ylim=(14, -14), aspect="equal",
              title=f"drift per PZT at lag {cal.DRIFT_LAG} (px/frame)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = parser(NAME, __doc__.split("\n")[0])
    p.add_argument("--logs", type=Path, nargs="+", default=list(DEFAULT_LOGS),
                   help="bench CSV logs or folders of them (each file one session)")
    p.add_argument("--chip", type=Path, default=DEFAULT_CHIP, help="chip mask (logs' pixels)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-fit", action="store_true",
                   help="only evaluate the current defaults (no fitting)")
    p.add_argument("--heldout-only", action="store_true",
                   help="only the leave-one-session-out check (no in-sample fit, no explain)")
    args = p.parse_args(argv)
    if argv is not None:  # write_result records sys.argv as the command
        sys.argv = [sys.argv[0], *argv]
    t0 = time.time()
    try:
        logs = cal.load_sessions(args.logs, max_rows=500 if args.quick else None)
        layout = cal.load_chip(args.chip)
        for lg in logs:
            cal.check_log_on_chip(lg, layout)
    except (cal.CalibrationError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"{len(logs)} sessions: " + ", ".join(f"{lg.name} ({len(lg)} frames)" for lg in logs)
          + f"; chip {layout.name} at {layout.um_per_px} um/px", flush=True)
    say = functools.partial(print, flush=True)
    summaries = {lg.name: cal.session_summary(lg, layout) for lg in logs}
    print(f"\n{'session':<26}{'min':>6}{'median':>8}{'p90':>7}{'zero':>7}{'along':>7}"
          f"{'Vpp':>6}{'2MHz':>6}{'blob r':>8}")
    for name, s in summaries.items():
        print(f"{name:<26}{s['minutes']:>6.1f}{s['median_interp']:>8.2f}{s['p90']:>7.2f}"
              f"{s['zero_frac']:>7.3f}{s['mean_along_drift']:>7.2f}{s['vpp_mean']:>6.1f}"
              f"{s['frac_2mhz']:>6.2f}{s['blob_radius_px_median']:>8.2f}")
    bands = cal.FREQ_BANDS_HZ
    print("\ndrift along the commanded PZT by frequency band (px/frame; frames):")
    print(f"{'session':<26}" + "".join(f"{f'{lo / 1e6:.1f}-{hi / 1e6:.1f} MHz':>20}"
                                         for lo, hi in zip(bands[:-1], bands[1:], strict=True)))
    for name, s in summaries.items():
        print(f"{name:<26}" + "".join(
            f"{'-' if a is None else f'{a:.2f}':>13} ({c:>5})"
            for a, c in zip(s["along_by_band"], s["count_by_band"], strict=True)))
    defaults = PhysicsConfig()
    seed, eval_seed = args.seed, args.seed + 1
    reals = {lg.name: cal.log_statistics(lg, layout) for lg in logs}
    detail: dict = {"sessions": summaries, "data": {
        "files": [f for lg in logs for f in lg.files], "frames": [len(lg) for lg in logs],
        "chip": layout.name, "um_per_px": layout.um_per_px, "quick": args.quick}}

    # Defaults and lab-sim on each session (no fitting).
    base_err, per_plot = {}, {}
    for lg in logs:
        _, sim0, e0 = cal.evaluate(lg, layout, defaults, eval_seed, reals[lg.name])
        _, _, el = cal.evaluate(lg, layout, PhysicsConfig.lab_sim(), eval_seed, reals[lg.name])
        base_err[lg.name] = {"defaults": e0, "lab_sim": el}
        per_plot[lg.name] = {"real": reals[lg.name], "defaults": sim0}
    if args.no_fit:
        real = cal.log_statistics(cal.concat(logs), layout)
        sim = cal.pooled_statistics(logs, layout, [defaults] * len(logs), eval_seed)
        errors = cal.relative_errors(sim, real)
        headline = headline_of(errors)
        print("\n" + cal.table({"real": real, "defaults": sim}))
        detail.update(relative_errors=errors, per_session=base_err)
        _finish(args, headline, detail, per_plot, t0, INSAMPLE_KEYS, TARGET_INSAMPLE)
        return 0

    if args.heldout_only:
        heldout = _heldout(logs, layout, seed, args.quick, say)
        headline = _heldout_headline(heldout)
        detail.update(heldout=heldout, baselines=base_err,
                      targets={k: TARGET_HELDOUT for k in HELDOUT_KEYS},
                      passed_heldout=all(headline[k] < TARGET_HELDOUT for k in HELDOUT_KEYS))
        _finish(args, headline, detail, per_plot, t0, HELDOUT_KEYS, TARGET_HELDOUT)
        return 0

    # 2. In-sample: shared physics + per-session factors fitted on every session.
    print("\nfitting the shared physics on all sessions ...", flush=True)
    rounds = 1 if args.quick else 2
    total = cal.shared_fit_steps(len(logs), FACTORS, rounds, args.quick)
    with StepProgress(total, "shared fit") as bar:
        fit = cal.fit_shared(logs, layout, defaults, FACTORS, rounds=rounds,
                             latencies=None if args.quick else (4, 5, 6), seed=seed,
                             quick=args.quick, log=say,
                             on_step=lambda e: bar.advance(e["step"]), drive_laws=LAWS)
    cfgs = [f.apply(fit.physics) for f in fit.factors]
    real = cal.log_statistics(cal.concat(logs), layout)
    sim = cal.pooled_statistics(logs, layout, cfgs, eval_seed)
    errors = cal.relative_errors(sim, real)
    insample = {}
    for lg, c, f in zip(logs, cfgs, fit.factors, strict=True):
        _, s, e = cal.evaluate(lg, layout, c, eval_seed, reals[lg.name])
        insample[lg.name] = {"factors": f.as_dict(), "errors": e}
        per_plot[lg.name]["calibrated"] = s
    print(cal.table({"real (pooled)": real, "calibrated": sim}))

    # 3. Which factors explain the differences (on the package defaults).
    print("\nwhich session factors explain the differences (on the default physics) ...",
          flush=True)
    explain = cal.explain_sessions(logs, layout, defaults, seed, quick=args.quick,
                                   steps=[(), FACTORS] if args.quick else None)
    print(f"{'session':<26}{'factors':<34}{'median':>7}{'p90':>7}{'drift':>7}{'zero':>7}"
          f"{'drive':>7}{'reson':>7}{'noise':>7}{'burst':>7}{'pzt':>11}")
    for name, rows in explain["sessions"].items():
        for r in rows:
            fi = r["fitted"]
            print(f"{name:<26}{'+'.join(r['factors']) or '(none)':<34}{r['median_rel_err']:>7.3f}"
                  f"{r['p90_rel_err']:>7.3f}{r['drift_rel_err']:>7.3f}{r['zero_frac_err']:>7.3f}"
                  f"{fi['drive']:>7.3f}{fi['resonance']:>7.3f}{fi['noise']:>7.3f}"
                  f"{fi['burst']:>7.3f}{min(fi['pzt']):>6.2f}-{max(fi['pzt']):.2f}")
    chosen = [r for rows in explain["sessions"].values() for r in rows
              if tuple(r["factors"]) == FACTORS]
    rnd = Randomization.default()
    coverage = {name: r["fitted"] for name, r in zip(explain["sessions"], chosen, strict=True)}

    # 4. Leave one session out.
    heldout = _heldout(logs, layout, seed, args.quick, say) if len(logs) >= 2 else []
    worst = {k: v for k, v in _heldout_headline(heldout).items() if k in HELDOUT_KEYS}
    headline = {**_heldout_headline(heldout), **headline_of(errors)}

    print(f"\n{'errors':<26}{'median':>8}{'p90':>7}{'drift':>7}   (in-sample | held-out 80% "
          "| defaults | lab-sim)")
    held_by = {h["heldout"]: h for h in heldout}
    for lg in logs:
        n = lg.name
        cells = [insample[n]["errors"], held_by[n]["errors"] if n in held_by else None,
                 base_err[n]["defaults"], base_err[n]["lab_sim"]]
        print(f"{n:<26}" + " | ".join(
            "   n/a" if e is None else
            f"{e['displacement_median_interp_rel_err']:.2f}/{e['displacement_p90_rel_err']:.2f}/"
            f"{e['drift_rel_err']:.2f}" for e in cells))
    detail.update({
        "targets": {**{k: TARGET_HELDOUT for k in HELDOUT_KEYS},
                    **{k: TARGET_INSAMPLE for k in INSAMPLE_KEYS}},
        "passed_heldout": bool(worst) and all(v < TARGET_HELDOUT for v in worst.values()),
        "passed_insample": all(headline[k] < TARGET_INSAMPLE for k in INSAMPLE_KEYS),
        "definitions": {
            "in-sample": "shared physics and per-session factors fitted on all sessions; "
                         "errors of the pooled replay (each session with its factors), "
                         "evaluation seed != fit seed",
            "heldout": "shared physics fitted on the other sessions from "
                       "calibration.uninformed_physics() (no log seen; the defaults are "
                       f"fitted on every session) (factors {FACTORS} "
                       f"per session), factors {cal.SHORT_LOG_FACTORS} on the held-out "
                       f"session's first {HEADFRACTION:.0%} rows, errors on its remaining "
                       "rows; headline: the worst held-out session; errors_real_head_vs_rest:"
                       " the real head's own statistics against the rest; drive_law: the "
                       f"law of {list(LAWS)} chosen on the training sessions only "
                       "(calibration.fit_drive_law); sampling_floor: the mean errors of "
                       "episode-bootstrap resamples of the held-out rest against itself "
                       "(calibration.sampling_floor), what an exact simulator would show",
            "heldout episodes_split": "diagnostic: the same shared physics, factors fitted "
                                      "on every 5th episode of the held-out session, errors "
                                      "on its other episodes",
            "displacement_median_rel_err": "relative error of the smoothed median "
                                           "(mid-step CDF); the plain median's is "
                                           "displacement_median_raw_rel_err",
            "drift_rel_err": "mean over PZTs of |drift_sim - drift_real| / |drift_real| "
                             f"(drift at lag {cal.DRIFT_LAG}, px/frame)",
            "floors": f"relative errors divide by max(real, {cal.DISPLACEMENT_FLOOR_PX} px) "
                      f"(displacement) and max(|drift|, {cal.DRIFT_FLOOR_PX} px/frame)",
            "evaluation_seed": eval_seed},
        "shared_physics": cal.physics_params(fit.physics),
        "shared_fit": fit.record,
        "insample": insample, "relative_errors": errors, "statistics_pooled": {
            "real": real, "calibrated": sim},
        "explain": explain, "factors_on_defaults": coverage,
        "randomization_default": {k: getattr(rnd, k) for k in
                                  ("drive", "resonance_scale", "noise_scale", "pzt", "burst")},
        "heldout": heldout, "baselines": base_err,
        "previous_defaults": cal.physics_params(defaults),
    })
    _finish(args, headline, detail, per_plot, t0, HELDOUT_KEYS, TARGET_HELDOUT)
    return 0


def _heldout(logs, layout, seed: int, quick: bool, say) -> list[dict]:
    """The leave-one-session-out check for every session in turn, printed as it goes."""
    heldout = []
    for i, lg in enumerate(logs):
        print(f"\nheld out: {lg.name} (shared physics on the others, factors on its first "
              f"{HEADFRACTION:.0%}) ...", flush=True)
        total = cal.heldout_steps(len(logs), FACTORS, quick=quick, episodes_too=True)
        with StepProgress(total, "held out") as bar:
            h = cal.heldout_check(logs, layout, i, None, FACTORS, HEADFRACTION, seed,
                                  quick, log=say, episodes_too=True,
                                  on_step=lambda e: bar.advance(e["step"]), drive_laws=LAWS)
        heldout.append(h)
        ep = h["episodes_split"]
        law = h["drive_law"]
        print(f"  factors {h['factors']}\n  rest: " + ", ".join(
            f"{k} {v:.3f}" for k, v in _short(h["errors"]).items())
            + "\n  shared only: " + ", ".join(
            f"{k} {v:.3f}" for k, v in _short(h["errors_shared_only"]).items())
            + "\n  the real head itself vs the rest: " + ", ".join(
            f"{k} {v:.3f}" for k, v in _short(h["errors_real_head_vs_rest"]).items())
            + f"\n  factors on every {ep['every']}th episode, check on the others: "
            + ", ".join(f"{k} {v:.3f}" for k, v in _short(ep["errors"]).items())
            + f"\n  drive law of the training sessions: Vpp^{law['vpp_exponent']:g} "
            f"R^{law['size_exponent']:g}; sampling floor of the rest (episode bootstrap): "
            "median {displacement_median_interp_rel_err:.3f}, p90 {displacement_p90_rel_err:.3f}"
            ", drift {drift_rel_err:.3f}".format(**h["sampling_floor"]), flush=True)
    return heldout


def _heldout_headline(heldout: list[dict]) -> dict:
    """The worst held-out session's errors, and the worst sampling floor beside them."""
    if not heldout:
        return {}
    return {
        "heldout_worst_median_rel_err": round(max(
            h["errors"]["displacement_median_interp_rel_err"] for h in heldout), 4),
        "heldout_worst_p90_rel_err": round(max(
            h["errors"]["displacement_p90_rel_err"] for h in heldout), 4),
        "heldout_worst_drift_rel_err": round(max(
            h["errors"]["drift_rel_err"] for h in heldout), 4),
        # what an exact simulator would still show on the held-out rests
        "heldout_sampling_floor_worst_drift": round(max(
            h["sampling_floor"]["drift_rel_err"] for h in heldout), 4),
    }


def _finish(args, headline: dict, detail: dict, per_plot: dict, t0: float, keys: tuple,
            target: float) -> None:
    png = out_path(NAME, args).with_suffix(".png")
    png.parent.mkdir(parents=True, exist_ok=True)
    plot(per_plot, png)
    detail["plot"] = str(png.relative_to(ROOT) if png.is_relative_to(ROOT) else png)
    write_result(NAME, args, headline, cal.jsonable(detail), t0)
    ok = all(k in headline and headline[k] < target for k in keys)
    print(f"targets < {target} on {', '.join(keys)}: {'passed' if ok else 'NOT passed'}; "
          f"plot {png}; {time.time() - t0:.0f} s")


if __name__ == "__main__":
    sys.exit(main())
