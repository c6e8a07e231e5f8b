"""Localization-from-motion benchmark: pointd's solver vs the thesis method, side by side.

Reproduces the thesis's evaluation (4.4.4 accuracy, 5.2 identification) on simulated sessions
(benchmarks/lfm_cases.py). For every window length and odometry noise sigma, each replica draws
one pointing segment and two robots (the followed one and a decoy flying the other shape, both
with VO noise and random frames), then runs both solvers on the same data and records the head
position error, whether the smaller residual picks the followed robot, and the solve times.
The accuracy verdicts list the cells where a method's median or p90 is above the thesis
method's, and which of those are beyond sampling noise: the paired bootstrap 90% interval of
the difference (same windows, resampled together) lies above zero.

A second section measures identification where pointd chooses the paths: the same operator and
odometry models on the localization patterns the daemon flies (pointd.core.interaction), two robots
with every method and four robots with pointd; windows start anywhere in the first 10 s.

A third compares the localization methods a robot can use (benchmarks/frame_methods.py).

    python -m benchmarks.localization            # full run (~100 replicas per cell)
    python -m benchmarks.localization --quick    # a few replicas, < 1 minute
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.lfm_cases import (
    DURATIONS,
    SESSIONS,
    SIGMAS,
    head_error,
    make_pattern_case,
    make_rays,
    make_robot,
    other_session,
    thesis_localize,
    timed,
)
from pointd.core.localization import PointingNoise, localize, localize_lagged, warm_up

log = logging.getLogger(__name__)

#: Each method maps (rays, robot) to an estimate. "pointd" and "thesis" minimise the same
#: objective on the same pairs (robot positions at the ray times); "pointd+lag" also estimates
#: the arm's lag behind the robot (pointd.core.localization.localize_lagged) from the raw odometry;
#: "pointd+noise" also refines every lag's fit under the correlated pointing-noise model, at
#: any window length, and ranks robots by that score (identify_lagged with a PointingNoise).
NOISE = PointingNoise()

METHODS = {
    "pointd": lambda rays, rob: localize(rays.origins, rays.directions, rob.points),
    "thesis": lambda rays, rob: thesis_localize(rays.origins, rays.directions, rob.points),
    "pointd+lag": lambda rays, rob: localize_lagged(
        rays.t, rays.origins, rays.directions, rob.vo_t, rob.vo
    )[0],
    "pointd+noise": lambda rays, rob: localize_lagged(
        rays.t, rays.origins, rays.directions, rob.vo_t, rob.vo, min_duration=0.0, noise=NOISE
    )[0],
}


def _id_key(est) -> float:
    """What identification compares: the whitened score where a method has one, else residual."""
    score = getattr(est, "score", math.nan)
    return score if math.isfinite(score) else est.residual


def run_cell(rng: np.random.Generator, duration: float, replicas: int, sigmas=SIGMAS) -> dict:
    """All replicas of one window length, for every sigma (rays shared across sigmas)."""
    rec = {
        s: {f"{m}_{k}": [] for m in METHODS for k in ("err", "time", "id", "residual")}
        | {"pointd_uncertainty": []}
        for s in sigmas
    }
    for rep in range(replicas):
        session = SESSIONS[rep % len(SESSIONS)]
        rays = make_rays(rng, session, duration)
        decoy_session = other_session(rng, session)
        decoy_phase = float(rng.uniform())
        for sigma in sigmas:
            robot = make_robot(rng, session, rays.t, rays.phase0, sigma)
            decoy = make_robot(rng, decoy_session, rays.t, decoy_phase, sigma)
            r = rec[sigma]
            for name, fn in METHODS.items():
                est, dt = timed(fn, rays, robot)
                est_decoy = fn(rays, decoy)
                r[f"{name}_err"].append(head_error(est.transform(robot.head)))
                r[f"{name}_time"].append(dt)
                r[f"{name}_id"].append(bool(_id_key(est) < _id_key(est_decoy)))
                r[f"{name}_residual"].append(est.residual)
                if name == "pointd":
                    r["pointd_uncertainty"].append(est.uncertainty)
    return rec


PATTERN_DURATIONS = (1.0, 2.0, 3.0, 5.0, 10.0)


def run_pattern_cell(
    rng: np.random.Generator, duration: float, replicas: int, sigmas=SIGMAS
) -> dict:
    """Identification on the daemon's own patterns (lfm_cases.PatternCase), every sigma.

    Two-robot sessions run every method, as run_cell does on the thesis's sessions; four-robot
    sessions run pointd alone (correct when the followed robot ranks first among four)."""
    rec = {
        s: {f"{m}_id": [] for m in METHODS} | {"pointd_err": [], "pointd_id4": []} for s in sigmas
    }
    for _ in range(replicas):
        two = make_pattern_case(rng, 2, duration)
        four = make_pattern_case(rng, 4, duration)
        for sigma in sigmas:
            r = rec[sigma]
            robots = [two.robot(rng, k, sigma) for k in range(2)]
            for name, fn in METHODS.items():
                ests = [fn(two, rob) for rob in robots]
                keys = [_id_key(e) for e in ests]
                r[f"{name}_id"].append(bool(np.argmin(keys) == two.followed))
                if name == "pointd":
                    rob = robots[two.followed]
                    r["pointd_err"].append(head_error(ests[two.followed].transform(rob.head)))
            res4 = [
                localize(four.origins, four.directions, four.robot(rng, k, sigma).points).residual
                for k in range(4)
            ]
            r["pointd_id4"].append(bool(np.argmin(res4) == four.followed))
    return rec


def summarize_patterns(rec: dict) -> dict:
    """Identification rates (two and four robots) and pointd's head error on the patterns."""
    out = {"n": len(rec["pointd_id"])}
    for m in METHODS:
        out[f"{m}_id_rate"] = float(np.mean(rec[f"{m}_id"]))
    out["pointd_id4_rate"] = float(np.mean(rec["pointd_id4"]))
    out["pointd_median_m"] = float(np.median(rec["pointd_err"]))
    out["pointd_p90_m"] = float(np.percentile(rec["pointd_err"], 90))
    return out


def pattern_table(cells: dict) -> str:
    """One row per (sigma, duration) of the patterns section."""
    names = " | ".join(METHODS)
    lines = [
        f"| sigma | T [s] | id, 2 robots: {names} | id, 4 robots: pointd "
        "| head err med / p90 [m]: pointd |",
        "|---|---|" + "---|" * len(METHODS) + "---|---|",
    ]
    for key, row in cells.items():
        sigma, dur = key.split("@")
        ids = " | ".join(f"{100 * row[f'{m}_id_rate']:.1f}%" for m in METHODS)
        lines.append(
            f"| {sigma} | {dur} | {ids} | {100 * row['pointd_id4_rate']:.1f}% "
            f"| {row['pointd_median_m']:.3f} / {row['pointd_p90_m']:.3f} |"
        )
    return "\n".join(lines)


BOOTSTRAP = 2000  # resamples for the paired confidence intervals


def paired_ci(a: np.ndarray, b: np.ndarray, q: float, level: float = 0.9) -> list[float]:
    """Confidence interval of percentile_q(a) - percentile_q(b) over the same cases.

    A paired bootstrap: both methods ran on the same windows, so cases are resampled together
    and the interval reflects only how the methods differ, not how hard the cases were. With a
    fixed seed, so a rerun on the same results gives the same interval."""
    rng = np.random.default_rng(0)
    idx = rng.integers(0, len(a), (BOOTSTRAP, len(a)))
    diff = np.percentile(a[idx], q, axis=1) - np.percentile(b[idx], q, axis=1)
    tail = 100 * (1 - level) / 2
    return [float(np.percentile(diff, tail)), float(np.percentile(diff, 100 - tail))]


def summarize(rec: dict) -> dict:
    """Median / p90 errors, identification rate, median times for one (duration, sigma), and
    the paired 90% intervals of each method's median and p90 minus the thesis method's."""
    out = {"n": len(rec["pointd_err"])}
    thesis_err = np.asarray(rec["thesis_err"])
    for m in METHODS:
        err = np.asarray(rec[f"{m}_err"])
        out[f"{m}_median_m"] = float(np.median(err))
        out[f"{m}_p90_m"] = float(np.percentile(err, 90))
        out[f"{m}_id_rate"] = float(np.mean(rec[f"{m}_id"]))
        out[f"{m}_time_ms"] = float(np.median(rec[f"{m}_time"]) * 1e3)
        if m != "thesis":
            out[f"{m}_median_diff_ci_m"] = paired_ci(err, thesis_err, 50)
            out[f"{m}_p90_diff_ci_m"] = paired_ci(err, thesis_err, 90)
    ratio = np.asarray(rec["thesis_time"]) / np.asarray(rec["pointd_time"])
    out["speedup_median"] = float(np.median(ratio))
    out["speedup_of_medians"] = out["thesis_time_ms"] / out["pointd_time_ms"]
    res_p, res_t = np.asarray(rec["pointd_residual"]), np.asarray(rec["thesis_residual"])
    out["pointd_residual_not_worse"] = float(np.mean(res_p <= res_t * (1 + 1e-6) + 1e-12))
    unc = np.asarray(rec["pointd_uncertainty"])
    err = np.asarray(rec["pointd_err"])
    finite = np.isfinite(unc)
    out["pointd_uncertainty_median_m"] = float(np.median(unc[finite])) if finite.any() else None
    # Calibration: share of cases whose error is within twice the reported 1-sigma.
    out["pointd_within_2sigma"] = (
        float(np.mean(err[finite] <= 2 * unc[finite])) if finite.any() else None
    )
    return out


def markdown_table(results: dict) -> str:
    """One row per (sigma, duration): errors, identification and times of each method."""
    names = " | ".join(METHODS)
    lines = [
        f"| sigma | T [s] | head err med / p90 [m]: {names} | id: {names} "
        "| solve [ms]: pointd | thesis | speedup |",
        "|---|---|" + "---|" * (2 * len(METHODS)) + "---|---|---|",
    ]
    for key, row in results["cells"].items():
        sigma, dur = key.split("@")
        errs = " | ".join(f"{row[f'{m}_median_m']:.3f} / {row[f'{m}_p90_m']:.3f}" for m in METHODS)
        # One decimal: 199 of 200 must not read as 100%.
        ids = " | ".join(f"{100 * row[f'{m}_id_rate']:.1f}%" for m in METHODS)
        lines.append(
            f"| {sigma} | {dur} | {errs} | {ids} | {row['pointd_time_ms']:.2f} "
            f"| {row['thesis_time_ms']:.1f} | {row['speedup_median']:.0f}x |"
        )
    return "\n".join(lines)


def verdicts(results: dict) -> list[str]:
    """Checks of the issue's targets, as sentences."""
    cells = results["cells"]
    out = []
    in_range = {k: r for k, r in cells.items() if 1.0 <= float(k.split("@")[1]) <= 10.0}
    for m in ("pointd", "pointd+lag", "pointd+noise") if in_range else ():
        worse = [
            k
            for k, r in in_range.items()
            if r[f"{m}_median_m"] > r["thesis_median_m"] + 1e-3
            or r[f"{m}_p90_m"] > r["thesis_p90_m"] + 1e-3
        ]
        # Worse beyond sampling noise: the paired 90% interval of the difference is above 0.
        significant = [
            k
            for k, r in in_range.items()
            if r[f"{m}_median_diff_ci_m"][0] > 0.0 or r[f"{m}_p90_diff_ci_m"][0] > 0.0
        ]
        ratios = [
            r[f"{m}_median_m"] / r["thesis_median_m"]
            for r in in_range.values()
            if r["thesis_median_m"] > 0
        ]
        gain = f"median error {100 * (1 - float(np.mean(ratios))):.0f}% lower on average"
        if not worse:
            verdict = "median and p90 <= thesis in every cell"
        else:
            verdict = f"higher in {worse}, " + (
                f"significantly (paired 90% CI above 0) in {significant}"
                if significant
                else "none significantly (every paired 90% CI includes 0)"
            )
        out.append(f"accuracy {m} vs thesis (1-10 s): {verdict}; {gain}")
    if cells:
        not_worse = float(np.mean([r["pointd_residual_not_worse"] for r in cells.values()]))
        out.append(f"pointd residual <= thesis residual in {100 * not_worse:.1f}% of all solves")
    three = [r for k, r in cells.items() if float(k.split("@")[1]) == 3.0]
    if three:
        sp = float(np.median([r["speedup_median"] for r in three]))
        out.append(f"speed at 150 pairs (3 s): median speedup {sp:.0f}x (target >= 30x)")
    for where, group in (
        ("thesis sessions", cells),
        ("daemon patterns", results.get("patterns", {})),
    ):
        for dur, target in ((2.0, 0.9), (5.0, 1.0)):
            key = f"0.005@{dur:g}"
            if key not in group:
                continue
            row = group[key]
            rates = ", ".join(f"{m} {100 * row[f'{m}_id_rate']:.1f}%" for m in METHODS)
            ok = "ok" if row["pointd_id_rate"] >= target else "MISSED"
            out.append(
                f"identification, {where}, sigma=0.005, {dur:g} s: {rates} "
                f"(target {100 * target:.0f}% for pointd) {ok}"
            )
    return out


def _cell_order(item: tuple[str, dict]) -> tuple[float, float]:
    """Sort key of a "sigma@duration" cell: by sigma, then duration."""
    sigma, dur = item[0].split("@")
    return float(sigma), float(dur)


def methods_section(rng: np.random.Generator, replicas: int) -> dict:
    """Following vs predefined heading vs global frame on one population (frame_methods.py)."""
    from benchmarks.frame_methods import compare, table

    res = compare(rng, replicas)
    print(f"\nlocalization methods, {replicas} operators each (head and robot error, time to frame):")
    print(table(res))
    return res


def main(argv: list[str] | None = None) -> int:
    """Command-line entry: run, print progress and the table, write JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="few replicas (< 1 minute)")
    ap.add_argument("--replicas", type=int, default=None, help="replicas per cell")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("results") / "localization.json")
    ap.add_argument(
        "--durations", type=float, nargs="*", default=list(DURATIONS), help="window lengths, s"
    )
    ap.add_argument(
        "--pattern-durations",
        type=float,
        nargs="*",
        default=list(PATTERN_DURATIONS),
        help="window lengths of the daemon-patterns section, s (none: skip it)",
    )
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    replicas = args.replicas or (10 if args.quick else 100)
    rng = np.random.default_rng(args.seed)
    warm_up()  # compile the solver's numba kernels before anything is timed
    cells: dict[str, dict] = {}
    raw: dict[str, dict] = {}
    t_start = time.monotonic()
    print(
        f"localization benchmark: {replicas} replicas x {len(args.durations)} windows x "
        f"{len(SIGMAS)} sigmas, pointd vs thesis (BFGS from zero)",
        flush=True,
    )
    for dur in args.durations:
        rec = run_cell(rng, dur, replicas)
        for sigma in SIGMAS:
            key = f"{sigma:g}@{dur:g}"
            cells[key] = summarize(rec[sigma])
            raw[key] = rec[sigma]
            c = cells[key]
            print(
                f"  T={dur:>4g}s sigma={sigma:<5g} err med pointd {c['pointd_median_m']:.3f} "
                f"thesis {c['thesis_median_m']:.3f} +lag {c['pointd+lag_median_m']:.3f} "
                f"+noise {c['pointd+noise_median_m']:.3f} m | "
                f"id {100 * c['pointd_id_rate']:.1f}/{100 * c['thesis_id_rate']:.1f}/"
                f"{100 * c['pointd+lag_id_rate']:.1f}/{100 * c['pointd+noise_id_rate']:.1f}% | "
                f"{c['pointd_time_ms']:.2f} / "
                f"{c['thesis_time_ms']:.1f} ms  [{time.monotonic() - t_start:.0f} s]",
                flush=True,
            )
    print(
        f"daemon patterns: {replicas} replicas x {len(args.pattern_durations)} windows", flush=True
    )
    patterns: dict[str, dict] = {}
    for dur in args.pattern_durations:
        rec = run_pattern_cell(rng, dur, replicas)
        for sigma in SIGMAS:
            key = f"{sigma:g}@{dur:g}"
            patterns[key] = c = summarize_patterns(rec[sigma])
            raw[f"patterns/{key}"] = rec[sigma]
            ids = "/".join(f"{100 * c[f'{m}_id_rate']:.1f}" for m in METHODS)
            print(
                f"  T={dur:>4g}s sigma={sigma:<5g} id 2 robots {ids}% | 4 robots pointd "
                f"{100 * c['pointd_id4_rate']:.1f}%  [{time.monotonic() - t_start:.0f} s]",
                flush=True,
            )
    methods = methods_section(rng, replicas)
    # Sort rows by sigma then duration for the tables.
    cells = dict(sorted(cells.items(), key=_cell_order))
    patterns = dict(sorted(patterns.items(), key=_cell_order))
    results = {
        "config": {
            "replicas": replicas,
            "seed": args.seed,
            "durations_s": args.durations,
            "pattern_durations_s": args.pattern_durations,
            "sigmas": list(SIGMAS),
            "sessions": [s.__dict__ for s in SESSIONS],
            "python": platform.python_version(),
            "elapsed_s": time.monotonic() - t_start,
        },
        "cells": cells,
        "patterns": patterns,
        "methods": methods,
    }
    results["verdicts"] = verdicts(results)
    table = markdown_table(results)
    print()
    print(table)
    if patterns:
        print()
        print("Identification on the daemon's own patterns (pointd.core.interaction.session_patterns):")
        print(pattern_table(patterns))
    print()
    for v in results["verdicts"]:
        print(v)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    results["raw"] = {
        k: {
            kk: [None if isinstance(x, float) and not math.isfinite(x) else x for x in vv]
            for kk, vv in v.items()
        }
        for k, v in raw.items()
    }
    args.out.write_text(json.dumps(results, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
