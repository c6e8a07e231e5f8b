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

A fourth section runs the daemon's own path (`--daemon-only`, `--people N`): the real Engine fed
a simulated person of the population (pointd.sim.population) and a robot (pointd.sim.trials),
`command("localize")`, scored when it accepts: acceptance, time to accept and head error per
population decile, next to the thesis method at a fixed 5 s window on the same sessions;
`--candidates` compares engine settings on the same sessions (how the defaults were chosen).

    python -m benchmarks.localization --daemon-only --people 200 --sessions 3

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
from pointd.core.engine import InteractionConfig
from pointd.core.localization import PointingNoise, localize, localize_lagged, warm_up
from pointd.core.pointing import BodyModel, PointingModel
from pointd.sim.population import deciles, draw_person, parse_people
from pointd.sim.trials import calibrate_person, run_trial, session_pairs
from pointd.sim.trials import head_error as head_error_frame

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


def run_cell(
    rng: np.random.Generator, duration: float, replicas: int, sigmas=SIGMAS, people=()
) -> dict:
    """All replicas of one window length, for every sigma (rays shared across sigmas); with
    `people` (population Persons) replica k is followed by people[k % len(people)]."""
    rec = {
        s: {f"{m}_{k}": [] for m in METHODS for k in ("err", "time", "id", "residual")}
        | {"pointd_uncertainty": []}
        for s in sigmas
    }
    for rep in range(replicas):
        session = SESSIONS[rep % len(SESSIONS)]
        rays = make_rays(rng, session, duration, people[rep % len(people)] if people else None)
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
    rng: np.random.Generator, duration: float, replicas: int, sigmas=SIGMAS, people=()
) -> dict:
    """Identification on the daemon's own patterns (lfm_cases.PatternCase), every sigma.

    Two-robot sessions run every method, as run_cell does on the thesis's sessions; four-robot
    sessions run pointd alone (correct when the followed robot ranks first among four)."""
    rec = {
        s: {f"{m}_id": [] for m in METHODS} | {"pointd_err": [], "pointd_id4": []} for s in sigmas
    }
    for rep in range(replicas):
        person = people[rep % len(people)] if people else None
        two = make_pattern_case(rng, 2, duration, person)
        four = make_pattern_case(rng, 4, duration, person)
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


# ------------------------------------------------------------------------------------------------
# The daemon's path: the real Engine, a population of simulated people
# ------------------------------------------------------------------------------------------------

#: Candidate engine settings the daemon section can compare on the same sessions (--candidates):
#: how the defaults in config/pointd.toml were chosen (by the worst population decile).
CANDIDATES: dict[str, dict] = {
    "default": {},
    "delay0": {"loc_ray_delay_s": 0.0},
    "delay0.25": {"loc_ray_delay_s": 0.25},
    "noise": {"loc_noise_model": True},
    "min4.5": {"loc_min_duration_s": 4.5},
    "min5": {"loc_min_duration_s": 5.0},
    "unc0.2": {"loc_uncertainty_m": 0.2},
    "unc0.15": {"loc_uncertainty_m": 0.15},
    "unc0.2+min4.5": {"loc_uncertainty_m": 0.2, "loc_min_duration_s": 4.5},
    "unc0.2+noise": {"loc_uncertainty_m": 0.2, "loc_noise_model": True},
    "window6": {"loc_window_s": 6.0},
    # The defaults, for a user who ran `pointctl calibrate` first (pointd.sim.trials), and for
    # one who never gave their height (the thesis's default body).
    "calibrated": {},
    "noheight": {},
}
THESIS_WINDOW_S = 5.0


def run_daemon_trials(
    seeds: list[int], sessions: int, candidates: list[str], progress: bool = True
) -> list[dict]:
    """Every (person, session): each candidate's engine run to acceptance, and the thesis method
    (BFGS from zero, rays through the same configured body, odometry at the ray times) on the
    first THESIS_WINDOW_S seconds of the same session."""
    out = []
    t_start = time.monotonic()
    for i, seed in enumerate(seeds):
        person = draw_person(seed)
        model = PointingModel(BodyModel.from_height(person.height, person.handedness))
        cal = calibrate_person(person) if "calibrated" in candidates else None
        for s in range(sessions):
            rec = run_trial(person, s, record_s=THESIS_WINDOW_S)
            _, o, d, pts = session_pairs(rec, model, THESIS_WINDOW_S)
            est = thesis_localize(o, d, pts)
            row = {
                "person": seed,
                "session": s,
                "lag_true_s": person.lag_s,
                "wobble_deg": person.wobble_deg,
                "height": person.height,
                "thesis_err": head_error_frame(rec.frame, (*est.translation, est.yaw), rec.height),
            }
            for name in candidates:
                ic = InteractionConfig(**CANDIDATES[name])
                body = BodyModel(handedness=person.handedness) if name == "noheight" else None
                tr = run_trial(
                    person, s, ic, body, calibration=cal if name == "calibrated" else None
                )
                row[f"{name}_accepted"] = tr.accepted
                row[f"{name}_time"] = tr.time_to_accept_s
                row[f"{name}_err"] = tr.head_error_m
                row[f"{name}_lag"] = tr.lag_s
            if cal is not None:
                row["calibration_before_deg"] = cal["before_deg"]
                row["calibration_held_out_deg"] = cal["held_out_deg"]
            out.append(row)
        if progress and (i + 1) % max(1, len(seeds) // 20) == 0:
            done = out[-sessions:]
            errs = ", ".join(
                f"{n} {np.nanmedian([_nan(r[f'{n}_err']) for r in done]):.2f}" for n in candidates
            )
            print(
                f"  person {i + 1}/{len(seeds)} (seed {seed}): head err {errs}, thesis "
                f"{np.median([r['thesis_err'] for r in done]):.2f} m  "
                f"[{time.monotonic() - t_start:.0f} s]",
                flush=True,
            )
    return out


def _nan(x: float | None) -> float:
    return math.nan if x is None else float(x)


def _stats(values: list[float]) -> dict:
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if not len(v):
        return {"n": 0, "median": None, "p90": None}
    return {"n": len(v), "median": float(np.median(v)), "p90": float(np.percentile(v, 90))}


def summarize_daemon(rows: list[dict], name: str) -> dict:
    """One candidate against the thesis method: overall, per person, per population decile.

    People are ranked by how hard they are for both methods alike (their mean head error over
    sessions, averaged between the candidate and the thesis method, unaccepted sessions
    counted at the thesis's error), so neither method's noise picks the decile; decile 10 is
    the hardest tenth. Also the worst person (highest median error of the candidate)."""
    acc = [bool(r[f"{name}_accepted"]) for r in rows]
    out: dict = {
        "sessions": len(rows),
        "people": len({r["person"] for r in rows}),
        "acceptance": float(np.mean(acc)),
        "time_to_accept_s": _stats([_nan(r[f"{name}_time"]) for r in rows]),
        "head_err_m": _stats([_nan(r[f"{name}_err"]) for r in rows]),
        "thesis_head_err_m": _stats([r["thesis_err"] for r in rows]),
    }
    people: dict[int, list[dict]] = {}
    for r in rows:
        people.setdefault(r["person"], []).append(r)
    keys, per = [], []
    for pid, rs in people.items():
        ours = [_nan(r[f"{name}_err"]) for r in rs]
        th = [r["thesis_err"] for r in rs]
        both = [(o if math.isfinite(o) else t) + t for o, t in zip(ours, th, strict=True)]
        keys.append(float(np.mean(both)) / 2)
        per.append(
            {
                "person": pid,
                "median_m": float(np.nanmedian(ours)) if np.isfinite(ours).any() else None,
                "thesis_median_m": float(np.median(th)),
                "accepted": float(np.mean([bool(r[f"{name}_accepted"]) for r in rs])),
            }
        )
    worst = max(per, key=lambda p: -1.0 if p["median_m"] is None else p["median_m"])
    out["worst_person"] = worst
    groups = deciles(range(len(per)), keys)
    dec = []
    for k, members in enumerate(groups, start=1):
        ids = {per[int(i)]["person"] for i in members}
        rs = [r for r in rows if r["person"] in ids]
        if not rs:
            continue
        dec.append(
            {
                "decile": k,
                "people": len(ids),
                "acceptance": float(np.mean([bool(r[f"{name}_accepted"]) for r in rs])),
                "time_to_accept_s": _stats([_nan(r[f"{name}_time"]) for r in rs]),
                "head_err_m": _stats([_nan(r[f"{name}_err"]) for r in rs]),
                "thesis_head_err_m": _stats([r["thesis_err"] for r in rs]),
            }
        )
    out["deciles"] = dec
    if name == "calibrated":
        per_person = {r["person"]: r for r in rows}.values()  # one calibration per person
        out["calibration_refused"] = sum("calibration_before_deg" not in r for r in per_person)
        for key in ("calibration_before_deg", "calibration_held_out_deg"):
            out[key] = _stats([_nan(r.get(key)) for r in per_person])
    lags = np.asarray([_nan(r[f"{name}_lag"]) for r in rows])
    out["lag_used_share"] = float(np.mean(lags[np.isfinite(lags)] > 0)) if len(lags) else None
    return out


def lag_comparison(rows: list[dict], auto: str = "default", fixed: str = "delay0") -> list[dict]:
    """`auto` against `fixed` (lag 0) per decile of the person's true lag: median head errors,
    and the paired bootstrap 90% interval of their difference (sessions both accepted)."""
    both = [
        r for r in rows if r.get(f"{auto}_err") is not None and r.get(f"{fixed}_err") is not None
    ]
    out = []
    for k, members in enumerate(deciles(range(len(both)), [r["lag_true_s"] for r in both]), 1):
        rs = [both[int(i)] for i in members]
        if len(rs) < 2:
            continue
        a = np.array([r[f"{auto}_err"] for r in rs])
        b = np.array([r[f"{fixed}_err"] for r in rs])
        lags = [r["lag_true_s"] for r in rs]
        out.append(
            {
                "decile": k,
                "lag_s": [float(min(lags)), float(max(lags))],
                "sessions": len(rs),
                f"{auto}_median_m": float(np.median(a)),
                f"{fixed}_median_m": float(np.median(b)),
                "median_diff_ci_m": paired_ci(a, b, 50),
            }
        )
    return out


def daemon_table(summary: dict) -> str:
    """Per-decile rows of one candidate next to the thesis method at 5 s."""
    lines = [
        "| decile | people | accepted | time to accept med / p90 [s] "
        "| head err med / p90 [m]: daemon | thesis 5 s | daemon / thesis (median) |",
        "|---|---|---|---|---|---|---|",
    ]

    def fmt(st: dict) -> str:
        if not st["n"]:
            return "- / -"
        return f"{st['median']:.2f} / {st['p90']:.2f}"

    rows = [("all", summary), *((str(d["decile"]), d) for d in summary["deciles"])]
    for label, d in rows:
        ours, th = d["head_err_m"], d["thesis_head_err_m"]
        ratio = ours["median"] / th["median"] if ours["n"] and th["median"] else math.nan
        lines.append(
            f"| {label} | {d.get('people', '')} | {100 * d['acceptance']:.1f}% "
            f"| {fmt(d['time_to_accept_s'])} | {fmt(ours)} | {fmt(th)} | {ratio:.2f} |"
        )
    return "\n".join(lines)


def daemon_verdicts(summary: dict, name: str) -> list[str]:
    """The issue's targets for one candidate, as sentences."""
    out = []
    acc = summary["acceptance"]
    out.append(
        f"daemon path [{name}]: accepted in {100 * acc:.1f}% of {summary['sessions']} sessions "
        f"(target >= 95%) {'ok' if acc >= 0.95 else 'MISSED'}"
    )
    tta = summary["time_to_accept_s"]["median"]
    if tta is not None:
        out.append(
            f"daemon path [{name}]: median time to accept {tta:.2f} s (target <= 5 s) "
            f"{'ok' if tta <= 5.0 else 'MISSED'}"
        )
    for label, d in (("all people", summary), ("worst decile", summary["deciles"][-1])):
        ours, th = d["head_err_m"]["median"], d["thesis_head_err_m"]["median"]
        if ours is None or not th:
            continue
        gain = 1.0 - ours / th
        out.append(
            f"daemon path [{name}], {label}: median head error {ours:.3f} m vs thesis 5 s "
            f"{th:.3f} m, {100 * gain:+.0f}% lower (target >= 20% lower) "
            f"{'ok' if gain >= 0.2 else 'MISSED'}"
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
    ap.add_argument(
        "--people",
        default=None,
        help="daemon-path section: N people (seeds 0..N-1) or a seed range A-B "
        "(default: 200 with --daemon-only, 3 with --quick, else 0: skipped)",
    )
    ap.add_argument("--sessions", type=int, default=None, help="sessions per person (default 3)")
    ap.add_argument(
        "--candidates",
        nargs="*",
        default=["default"],
        choices=list(CANDIDATES),
        help="engine settings to compare on the same sessions (daemon-path section)",
    )
    ap.add_argument(
        "--daemon-only", action="store_true", help="only the daemon-path section"
    )
    ap.add_argument(
        "--rows",
        type=Path,
        nargs="*",
        default=None,
        help="summarize the daemon-path rows of earlier runs' JSON instead of running (merges "
        "runs split over seed ranges)",
    )
    args = ap.parse_args(argv)
    if args.daemon_only:
        args.durations, args.pattern_durations = [], []
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    replicas = args.replicas or (10 if args.quick else 100)
    rng = np.random.default_rng(args.seed)
    warm_up()  # compile the solver's numba kernels before anything is timed
    cells: dict[str, dict] = {}
    raw: dict[str, dict] = {}
    # With --people, the thesis-session and pattern sections cycle through those people too
    # (default: the one simulated operator of lfm_cases, comparable with the thesis's figures).
    section_people = [draw_person(s) for s in parse_people(args.people)] if args.people not in (
        None,
        "0",
    ) else []
    t_start = time.monotonic()
    print(
        f"localization benchmark: {replicas} replicas x {len(args.durations)} windows x "
        f"{len(SIGMAS)} sigmas, pointd vs thesis (BFGS from zero)",
        flush=True,
    )
    for dur in args.durations:
        rec = run_cell(rng, dur, replicas, people=section_people)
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
        rec = run_pattern_cell(rng, dur, replicas, people=section_people)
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
    people_spec = args.people
    if people_spec is None:  # the daemon path is slow: 200 people with --daemon-only, else few
        people_spec = "200" if args.daemon_only else ("3" if args.quick else "0")
    seeds = [] if people_spec == "0" or args.rows else parse_people(people_spec)
    sessions = args.sessions or 3
    daemon: dict[str, dict] = {}
    if seeds:
        print(
            f"daemon path: {len(seeds)} people x {sessions} sessions, engine "
            f"{', '.join(args.candidates)} vs thesis at {THESIS_WINDOW_S:g} s",
            flush=True,
        )
        rows = run_daemon_trials(seeds, sessions, args.candidates)
    if args.rows:
        rows = [r for f in args.rows for r in json.loads(f.read_text())["raw"]["daemon"]["rows"]]
        seeds = sorted({r["person"] for r in rows})
    if seeds:
        raw["daemon"] = {"rows": rows}
        for name in args.candidates:
            daemon[name] = summarize_daemon(rows, name)
        if {"default", "delay0"} <= set(args.candidates):
            daemon["lag_vs_zero"] = {"by_true_lag_decile": lag_comparison(rows)}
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
        "daemon": daemon,
    }
    results["config"]["people"] = seeds
    results["config"]["sessions_per_person"] = sessions
    results["verdicts"] = verdicts(results)
    for name, summary in daemon.items():
        if name != "lag_vs_zero":
            results["verdicts"] += daemon_verdicts(summary, name)
    for d in daemon.get("lag_vs_zero", {}).get("by_true_lag_decile", []):
        lo, hi = d["median_diff_ci_m"]
        if lo > 0:
            verdict = "worse beyond sampling noise"
        elif hi < 0:
            verdict = "better beyond sampling noise"
        else:
            verdict = "no difference beyond sampling noise"
        results["verdicts"].append(
            f"lag auto vs 0, true lag {d['lag_s'][0]:.2f}-{d['lag_s'][1]:.2f} s: median head error "
            f"{d['default_median_m']:.3f} vs {d['delay0_median_m']:.3f} m, paired 90% CI of the "
            f"difference [{lo:+.3f}, {hi:+.3f}] m: {verdict}"
        )
    table = markdown_table(results) if cells else ""
    print()
    print(table)
    for name, summary in daemon.items():
        if name == "lag_vs_zero":
            continue
        print()
        print(f"Daemon path [{name}], by population decile (10 = hardest):")
        print(daemon_table(summary))
        w = summary["worst_person"]
        print(
            f"worst person: seed {w['person']}, median head error {w['median_m']} m "
            f"(thesis {w['thesis_median_m']:.3f} m), accepted {100 * w['accepted']:.0f}%"
        )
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
