"""Localization methods compared on the simulated population: following (4.4), predefined
heading (4.3), global frame (4.1). Called from benchmarks/localization.py (`--methods`).

Every replica draws one operator and one hovering robot as the daemon-pattern cases do
(benchmarks/lfm_cases.py: 1.2-4 m away, 1.0-1.5 m up, any bearing, the offset-shoulder arm
with lag, tremor, wobble and IMU drift seen through the thesis model), then finds T_hr:

* following: the robot flies its localization pattern, the operator follows it for the
  daemon's minimum window (`loc_min_duration_s`, 4 s) and for 10 s; pointd's solver.
* heading: the robot was set down facing away from the operator with a placement error
  uniform in +-`PLACEMENT_DEG` (our assumption: the thesis gives none), the operator points
  at it and holds still for `engage_hold_s`; the last ray fixes the frame
  (pointd.core.frames.frame_from_heading).
* markers: the robot carries an ArUco cube (8 cm faces); the operator aims the wrist camera
  (a 600 px focal length) at it; the detection's pose has 1 deg of rotation noise and the
  depth error of 1 px of corner noise; the system places the camera from its body model
  (the thesis's, no shoulder offset) and the IMU's arm direction (2 deg of heading error).
* global: the trackers give the operator's pose with errors N(0, sigma) per axis: "mocap"
  (1 cm, 0.5 deg: the thesis's motion capture) and "phone" (10 cm, 5 deg: an AR pose or
  a compass heading, 4.1/4.5).

Errors, per method, median / p90 / worst over the population: the head error of 4.4.4 (where
the frame puts the operator's head) and the robot error (where it puts the robot itself, m,
which is what pointing at a robot to select it needs); time to a usable frame.
"""

from __future__ import annotations

import math

import numpy as np

from benchmarks.lfm_cases import (
    MODEL,
    PATTERN_ALTITUDE,
    PATTERN_DISTANCE,
    TRUE_BODY,
    _rz,
    follow,
    head_error,
    make_pattern_case,
    random_frame,
    ray_times,
)
from pointd.core.frames import frame_from_heading, frame_from_world
from pointd.core.localization import localize
from pointd.core.markers import (
    FACES,
    Arm,
    MarkerSpec,
    detection_from_truth,
    frame_from_marker,
    visible_face,
)
from pointd.core.pointing import Ray
from pointd.core.settings import InteractionConfig

PLACEMENT_DEG = 15.0
TRACKERS = {"mocap": (0.01, 0.5), "phone": (0.10, 5.0)}
SIGMA_VO = 0.005  # m per odometry step, the middle of the thesis's range
HEAD = np.array([0.0, 0.0, 1.83])
_IC = InteractionConfig()


def _to_h(frame: tuple, p: np.ndarray) -> np.ndarray:
    return _rz(frame[3]) @ np.asarray(p) + np.asarray(frame[:3])


def _errors(frame_est: tuple, yaw: float, trans: np.ndarray, robot_r: np.ndarray) -> tuple[float, float]:
    """(head error, robot error) of an estimated frame against the true (yaw, trans)."""
    head_r = (HEAD - trans) @ _rz(yaw)
    head = head_error(_to_h(frame_est, head_r) - np.array([0.0, 0.0, 0.0]))
    true_robot = _rz(yaw) @ robot_r + trans
    return head, float(np.linalg.norm(_to_h(frame_est, robot_r) - true_robot))


def _following(rng: np.random.Generator, duration: float) -> tuple[float, float]:
    case = make_pattern_case(rng, 1, duration)
    rob = case.robot(rng, 0, SIGMA_VO)
    est = localize(case.origins, case.directions, rob.points)
    frame = (*est.translation, est.yaw)
    return _errors(frame, rob.yaw, rob.translation, case.starts_r[0])


def _hovering(rng: np.random.Generator) -> tuple[np.ndarray, float, np.ndarray]:
    """A robot hovering in front of the operator: its position in {H}, true yaw and trans."""
    dist = float(rng.uniform(*PATTERN_DISTANCE))
    bearing = float(rng.uniform(-math.pi, math.pi))
    p_h = np.array([dist * math.cos(bearing), dist * math.sin(bearing), rng.uniform(*PATTERN_ALTITUDE)])
    return p_h, bearing, p_h


def _heading(rng: np.random.Generator) -> tuple[float, float]:
    p_h, bearing, _ = _hovering(rng)
    body_yaw_h = bearing + math.radians(float(rng.uniform(-PLACEMENT_DEG, PLACEMENT_DEG)))
    # its odometry frame: any origin, any yaw; the robot's own heading in {R} follows from it
    yaw, trans = random_frame(rng)
    trans = np.array([trans[0], trans[1], 0.0])  # same floor
    robot_r = (p_h - trans) @ _rz(yaw)
    robot_yaw_r = body_yaw_h - yaw
    t = ray_times(_IC.engage_hold_s)
    origins, dirs = follow(rng, lambda tt: np.tile(p_h, (len(tt), 1)), t)
    ray = Ray(origins[-1], dirs[-1] / np.linalg.norm(dirs[-1]))
    frame = frame_from_heading(ray, robot_r, robot_yaw_r)
    if frame is None:
        return math.inf, math.inf
    return _errors(frame, yaw, trans, robot_r)


CUBE = MarkerSpec("r", 0, size_m=0.08)
FOCAL_PX = 600.0


def _markers(rng: np.random.Generator) -> tuple[float, float]:
    p_h, _, _ = _hovering(rng)
    yaw, trans = random_frame(rng)
    trans = np.array([trans[0], trans[1], 0.0])
    frame = (*trans, yaw)
    robot_r = (p_h - trans) @ _rz(yaw)
    robot_yaw_r = float(rng.uniform(-math.pi, math.pi))
    s = TRUE_BODY.shoulder
    aim = (p_h - s) / np.linalg.norm(p_h - s)
    true_arm = Arm(s, s + TRUE_BODY.arm_length * aim)
    seen = []
    for face in range(FACES):
        r_cm, t_cm = detection_from_truth(true_arm, CUBE, face, frame, robot_r, robot_yaw_r)
        if visible_face(r_cm, t_cm):
            seen.append((face, r_cm, t_cm))
    # the face most turned toward the camera (its normal against the line of sight)
    face, r_cm, t_cm = min(seen, key=lambda f: float(f[1][:, 2] @ f[2]) / float(np.linalg.norm(f[2])))
    z = float(np.linalg.norm(t_cm))
    t_cm = t_cm * (1 + rng.normal(0, z / (FOCAL_PX * CUBE.size_m)))
    w = rng.normal(0, math.radians(1.0), 3)
    r_cm = (np.eye(3) + np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])) @ r_cm
    heading = math.radians(rng.normal(0, 2.0))
    m = MODEL.body
    model_arm = Arm(m.shoulder, m.shoulder + m.arm_length * (_rz(heading) @ aim))
    est = frame_from_marker(model_arm, CUBE, face, r_cm, t_cm, robot_r, robot_yaw_r)
    return _errors(est, yaw, trans, robot_r)


def _global(rng: np.random.Generator, sigma_m: float, sigma_deg: float) -> tuple[float, float]:
    p_h, _, _ = _hovering(rng)
    # the user's true pose in {W} (= the robot's odometry frame): any place, any heading
    user_w = (*rng.uniform(-5, 5, 2), 0.0, float(rng.uniform(-math.pi, math.pi)))
    true = frame_from_world(user_w)
    measured = (
        user_w[0] + rng.normal(0, sigma_m), user_w[1] + rng.normal(0, sigma_m), 0.0,
        user_w[3] + math.radians(rng.normal(0, sigma_deg)),
    )  # fmt: skip
    est = frame_from_world(measured)
    robot_r = _rz(-true[3]) @ (p_h - np.asarray(true[:3]))
    return _errors(est, true[3], np.asarray(true[:3]), robot_r)


def _stats(xs: list[float]) -> dict:
    a = np.asarray(xs, dtype=float)
    return {
        "median": float(np.median(a)),
        "p90": float(np.percentile(a, 90)),
        "worst": float(a.max()),
    }


def compare(rng: np.random.Generator, replicas: int) -> dict:
    """Every method over `replicas` operators; returns per method head/robot error and time."""
    runs = {
        f"following {_IC.loc_min_duration_s:g} s": (lambda: _following(rng, _IC.loc_min_duration_s), _IC.loc_min_duration_s),
        "following 10 s": (lambda: _following(rng, 10.0), 10.0),
        "heading": (lambda: _heading(rng), _IC.engage_hold_s),
        "markers": (lambda: _markers(rng), 3 / 15.0),
        "global mocap": (lambda: _global(rng, *TRACKERS["mocap"]), 0.0),
        "global phone": (lambda: _global(rng, *TRACKERS["phone"]), 0.0),
    }  # fmt: skip
    out = {}
    for name, (fn, t_frame) in runs.items():
        heads, robots = zip(*(fn() for _ in range(replicas)), strict=True)
        out[name] = {
            "head_error_m": _stats(list(heads)),
            "robot_error_m": _stats(list(robots)),
            "time_to_frame_s": t_frame,
        }
    return out


def table(res: dict) -> str:
    """A markdown table of `compare`'s result."""
    lines = [
        "| method | time to frame | head error med / p90 / worst (m) | robot error med / p90 / worst (m) |",
        "|---|---|---|---|",
    ]
    for name, r in res.items():
        h, b = r["head_error_m"], r["robot_error_m"]
        lines.append(
            f"| {name} | {r['time_to_frame_s']:g} s | {h['median']:.2f} / {h['p90']:.2f} / {h['worst']:.2f} "
            f"| {b['median']:.2f} / {b['p90']:.2f} / {b['worst']:.2f} |"
        )
    return "\n".join(lines)


def main() -> None:
    """Standalone: `python -m benchmarks.frame_methods [--replicas N]`, JSON to results/."""
    import argparse
    import json
    from pathlib import Path

    from pointd.core.localization import warm_up

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--replicas", type=int, default=200)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("results") / "frame_methods.json")
    a = ap.parse_args()
    warm_up()
    res = compare(np.random.default_rng(a.seed), a.replicas)
    print(f"localization methods, {a.replicas} operators each:")
    print(table(res))
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps({"replicas": a.replicas, "seed": a.seed, "methods": res}, indent=1))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
