"""Bebop position controller across an airframe family: step overshoot, 5 cm settling, circle.

Each member of `tests.peers.bebop_peer.family()` (drag 0.3-0.8 /s, tilt time constant
0.08-0.3 s, odometry 5-10 Hz with 0-0.2 s extra latency, 0-2 m/s steady wind, a sagging
battery; every corner plus random members) is flown in simulated time by the driver's own
pure parts: the peer's `VehicleModel` at 200 Hz, odometry events at the member's rate and
latency into `drivers.bebop.Odometry`, PCMD from `PositionController` at 20 Hz with setpoints
at 50 Hz through `TargetVelocity`, as the driver does over the wire.

* the drone first holds itself for 3 s (PCMD flag 0, leaning into the wind, as after a
  take-off), then the controller takes over.
* step: hold the start 12 s (the wind estimate settles, as in a real hover), then a 1 m
  horizontal step; overshoot past the target along the step in % of the step, settling time =
  last time the horizontal error exceeds 5 cm (the run ends 8 s after the step).
* circle: the target of benchmarks._robotbench.follow_circle (r 1 m, 0.3 rad/s, z 1 +- 0.2 m);
  RMS and max 3-D error after 8 s.

The same is run with the memoryless PD law and gains this driver had before
(`position_control`, kp 1.0, kd 1.6, 15 deg) as the baseline. Prints the worst members and
the median/p90/worst, writes results/robots_bebop_family.json.

    python -m benchmarks.robots_bebop_family [--quick] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
from collections.abc import Callable
from pathlib import Path

from drivers.bebop import (
    BebopConfig,
    ControlParams,
    Odometry,
    Pcmd,
    PositionController,
    TargetVelocity,
    position_control,
)
from pointd.core.types import Setpoint, Vec3
from tests.peers.bebop_peer import Airframe, VehicleModel, family

REPO = Path(__file__).resolve().parents[1]
DT = 0.005
TAKEOVER_S = 3.0  # s of the drone's own hover before the controller takes over
Controller = Callable[[float, Odometry, Vec3, Vec3 | None], Pcmd]


def new_controller() -> tuple[Controller, float]:
    """The driver's controller with its default configuration; returns it and its max tilt."""
    params = BebopConfig(name="bench").control_params()
    ctl = PositionController(params)
    return (lambda t, odo, tgt, ff: ctl.update(t, odo, tgt, None, ff)), params.max_tilt


def old_controller() -> tuple[Controller, float]:
    """The memoryless PD law with the previous defaults (kp 1.0, kd 1.6, 15 deg)."""
    params = ControlParams(kp=1.0, kd=1.6, max_tilt=math.radians(15.0))

    def ctl(t: float, odo: Odometry, tgt: Vec3, ff: Vec3 | None) -> Pcmd:
        return position_control(odo.predict(t), odo.velocity, odo.yaw, tgt, params, None, ff)

    return ctl, params.max_tilt


def fly(
    af: Airframe,
    make: Callable[[], tuple[Controller, float]],
    target_at: Callable[[float], Vec3],
    seconds: float,
    takeover: float = TAKEOVER_S,
) -> list[tuple[float, Vec3, Vec3]]:
    """Fly one member for `seconds` of simulated time after `takeover` s of the drone's own
    hover (PCMD flag 0: it holds itself, leaning into the wind, as after a take-off);
    (t from the takeover, true position, target) per step."""
    ctl, max_tilt = make()
    m = VehicleModel.for_airframe(
        af, state="hovering", position=[0.0, 0.0, 1.0], yaw=0.3, max_tilt=max_tilt
    )
    odo, tv = Odometry(), TargetVelocity(1.0)
    queue: list[tuple[float, Vec3, float, tuple[float, float, float]]] = []
    next_tel = next_ctl = next_sp = 0.0
    pcmd: dict | None = None
    prev: Setpoint | None = None
    ff: Vec3 | None = None
    target = target_at(0.0)
    out = []
    for k in range(int((seconds + takeover) / DT)):
        t = k * DT - takeover
        if t >= next_tel - takeover - 1e-9:  # the drone samples its state; it arrives late
            next_tel += 1.0 / af.telemetry_hz
            v = m.velocity
            queue.append(
                (
                    t + af.latency,
                    (v[1], v[0], -v[2]),
                    m.position[2],
                    (math.pi / 2 - m.yaw, m.roll, -m.pitch),
                )
            )
        while queue and queue[0][0] <= t + 1e-9:
            _, ned, alt, attitude = queue.pop(0)
            odo.on_speed(t, ned)
            odo.on_altitude(alt)
            odo.on_attitude(*attitude)
        if t >= next_sp - 1e-9 and t >= 0.0:
            next_sp += 1.0 / 50.0
            target = target_at(t)
            sp = Setpoint(t, target)
            ff, prev = tv.update(prev, sp), sp
        if t >= next_ctl - 1e-9 and t >= 0.0 and odo.t is not None:
            next_ctl += 1.0 / 20.0
            c = ctl(t, odo, target, ff)
            pcmd = {"flag": 1, "roll": c.roll, "pitch": c.pitch, "yaw": c.yaw, "gaz": c.gaz}
        m.step(t, DT, pcmd)
        m.charge = max(0.0, m.charge - af.drain * DT)
        if t >= 0.0:
            out.append((t, (m.position[0], m.position[1], m.position[2]), target))
    return out


def step_response(af: Airframe, make: Callable, hold: float = 12.0, after: float = 8.0) -> dict:
    """1 m step along x after `hold` s: overshoot (%), 5 cm settling time (s)."""
    start, goal = (0.0, 0.0, 1.0), (1.0, 0.0, 1.0)
    run = fly(af, make, lambda t: start if t < hold else goal, hold + after)
    post = [(t - hold, p) for t, p, _ in run if t >= hold]
    overshoot = max(0.0, max(p[0] - goal[0] for _, p in post))
    settle = max(
        (t for t, p in post if math.hypot(p[0] - goal[0], p[1] - goal[1]) > 0.05), default=0.0
    )
    return {"overshoot_pct": round(100 * overshoot, 1), "settle_s": round(settle, 2)}


def circle(af: Airframe, make: Callable, seconds: float = 30.0, warm: float = 8.0) -> dict:
    """Track the follow_circle target; RMS and max 3-D error after `warm` s."""

    def at(t: float) -> Vec3:
        return (math.cos(0.3 * t) - 1.0, math.sin(0.3 * t), 1.0 + 0.2 * math.sin(0.5 * t))

    err = [math.dist(p, tgt) for t, p, tgt in fly(af, make, at, seconds) if t >= warm]
    return {
        "circle_rms_m": round(math.sqrt(sum(e * e for e in err) / len(err)), 3),
        "circle_max_m": round(max(err), 3),
    }


def summarise(rows: list[dict]) -> dict:
    """Median, p90 and worst of each metric over the members."""
    out = {}
    for key in ("overshoot_pct", "settle_s", "circle_rms_m", "circle_max_m"):
        vals = sorted(r[key] for r in rows)
        out[key] = {
            "median": round(statistics.median(vals), 3),
            "p90": vals[min(len(vals) - 1, int(0.9 * len(vals)))],
            "worst": vals[-1],
        }
    return out


def evaluate(members: list[Airframe], make: Callable) -> list[dict]:
    """Step and circle metrics per member."""
    rows = []
    for af in members:
        row = {"member": af.label(), **step_response(af, make), **circle(af, make)}
        row["meets_target"] = row["settle_s"] <= 3.0 and row["overshoot_pct"] < 20.0
        rows.append(row)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="corners only, no random members")
    ap.add_argument("--seconds", type=float, default=0.0, help="ignored (simulated time)")
    ap.add_argument("--out", default=str(REPO / "results"))
    args = ap.parse_args()
    members = family(random_members=0 if args.quick else 36)
    result: dict = {"members": len(members), "target": "settle <= 3 s and overshoot < 20 %"}
    for name, make in (("controller", new_controller), ("baseline_pd", old_controller)):
        rows = evaluate(members, make)
        result[name] = {
            "summary": summarise(rows),
            "meeting_target": sum(r["meets_target"] for r in rows),
            "rows": rows,
        }
        print(f"\n{name}: {result[name]['meeting_target']}/{len(rows)} members meet the target")
        print(f"{'member':46s} {'over %':>7s} {'settle s':>9s} {'circ rms':>9s} {'circ max':>9s}")
        for r in sorted(rows, key=lambda r: (r["settle_s"], r["overshoot_pct"]))[-5:]:
            print(
                f"{r['member']:46s} {r['overshoot_pct']:7.1f} {r['settle_s']:9.2f} "
                f"{r['circle_rms_m']:9.3f} {r['circle_max_m']:9.3f}"
            )
        for key, s in result[name]["summary"].items():
            print(
                f"  {key:14s} median {s['median']:8.3f}  p90 {s['p90']:8.3f}  worst {s['worst']:8.3f}"
            )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "robots_bebop_family.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out / 'robots_bebop_family.json'}")


if __name__ == "__main__":
    main()
