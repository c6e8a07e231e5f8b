"""Soak: one simulated hour of sessions with a fault injected every 30 s (issue 6).

Runs the pure engine with the simulated person and robot of `pointd.sim` (the 3D-study
scenario: one robot, known frame) in simulated time at 50 Hz, as fast as the CPU allows. A
scripted participant repeats sessions: take off, engage by pointing, steer the robot to a few
targets, land by command (if pointing cannot engage within 8 s, the operator engages by
command; counted). Every 30 s one fault from the list of issue 6 is injected, in turn:

  imu_disconnect  wearable link DISCONNECTED for 1 s, no samples
  imu_silent      notifications stop for 0.5 s, no link change
  imu_burst_gap   samples arrive in bursts of 4 (80 ms) for 2 s, then a 150 ms gap
  imu_jump        one isolated 150 deg glitch, then a 150 deg heading reset for 0.5 s
  robot_silent    no robot telemetry for 2 s (the link says nothing)
  robot_loss      30 % of telemetry and of setpoints lost for 5 s
  robot_restart   robot link DISCONNECTED for 1.5 s, then back
  daemon_restart  the engine is dropped mid-flight (SIGKILL), nothing ticks for 1 s, then a
                  new engine starts and meets the robot in the air
  stalled_loop    no tick for 0.5 s while the devices keep delivering (the watchdog's case)
  disk_full       a second recorder on a file that fails with ENOSPC after 4 kB is fed
                  for 2 s; its failure must be reported and the flight go on

A fault is *survived* when its specific check holds (an IMU fault while following holds the
robot within stale_timeout + one tick of the last good sample; robot silence or a restart
in the air is reported `robot_lost` and then `link_restored`; a daemon restart sends no
takeoff to the airborne robot; a disk-full recorder reports `recording_failed`)
and within 10 s after it ends the robot is neither LOST nor in EMERGENCY. Every input and
event goes to an MCAP recording (scene at 0.1 Hz) that is read back at the end: samples and events
recorded are counted against those produced. Memory (RSS, and tracemalloc with
`--tracemalloc`) is measured after a 60 s warm-up and at the end.

Usage: python -m benchmarks.soak [--minutes 60] [--out results] [--seed 0] [--tracemalloc]
Prints a summary and writes <out>/soak.json (and <out>/soak.mcap).
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import math
import random
import resource
import time
import tracemalloc
from pathlib import Path

import numpy as np

from pointd.core.actions import Hover, SendSetpoint, Takeoff
from pointd.core.engine import Engine, Event
from pointd.core.types import LinkState, LinkStatus, Sample
from pointd.record.recorder import Recorder, TappedEngine
from pointd.sim import scenarios
from pointd.sim.scenarios import USER, World
from tests.test_recorder import _FullDisk  # a file that fails with ENOSPC when full

log = logging.getLogger(__name__)

FAULT_PERIOD_S = 30.0
FIRST_FAULT_S = 25.0
RECOVERY_S = 10.0
FAULTS = (
    "imu_disconnect",
    "imu_silent",
    "imu_burst_gap",
    "imu_jump",
    "robot_silent",
    "robot_loss",
    "robot_restart",
    "daemon_restart",
    "stalled_loop",
    "disk_full",
)
DURATION = {
    "imu_disconnect": 1.0,
    "imu_silent": 0.5,
    "imu_burst_gap": 2.15,
    "imu_jump": 1.0,
    "robot_silent": 2.0,
    "robot_loss": 5.0,
    "robot_restart": 1.5,
    "daemon_restart": 1.0,
    "stalled_loop": 0.5,
    "disk_full": 2.0,
}
#: When a fault takes the stream away, after its start (s): the check needs the user engaged then.
KEY_MOMENT = {"imu_jump": 0.5, "imu_burst_gap": DURATION["imu_burst_gap"] - 0.15}
IMU_FAULTS = {"imu_disconnect", "imu_silent", "imu_burst_gap", "imu_jump"}
ROBOT = "cf1"
TARGETS = ((2.2, 1.0, 0.9), (3.0, -0.5, 1.3), (2.4, -1.0, 1.6))
FOLLOW_S = 12.0
SELECT_GIVE_UP_S = 8.0


def _rss_kib() -> int:
    """Resident set size now (KiB), from /proc; the peak from getrusage where /proc is absent."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def _yawed(q: tuple, deg: float) -> tuple:
    """`q` turned by `deg` about the world z axis."""
    h = math.radians(deg) / 2.0
    c, s = math.cos(h), math.sin(h)
    w0, x0, y0, z0 = q
    return (c * w0 - s * z0, c * x0 - s * y0, c * y0 + s * x0, c * z0 + s * w0)


class _EventSink:
    """Stands in for the Supervisor a recorder reports its errors to."""

    def __init__(self) -> None:
        self.events: list[tuple[str, dict]] = []
        self.engine = None

    def event(self, kind: str, /, **data: object) -> None:
        self.events.append((kind, data))


class SoakWorld(World):
    """The scenario World with fault injection, a recorder tap and no per-tick traces."""

    def __init__(self, seed: int, recorder: Recorder | None) -> None:
        self.recorder = recorder
        self.clock_t = 0.0
        sc = scenarios.study3d()
        self.config = sc.engine_config()
        super().__init__(sc, seed=seed, engine=self._new_engine())
        self.rng = random.Random(seed)
        self.fault: str | None = None
        self.fault_t0 = 0.0
        self.burst: list[Sample] = []
        self.samples_produced = 0
        self.events_produced = 0
        self.actions: list[tuple[float, object]] = []  # only while a fault is checked
        self.fault_events: list[Event] = []
        self.airborne_at_fault = False
        self.flight_at_fault: object = None
        self.side: tuple[Recorder, _EventSink] | None = None
        self.down = False  # the daemon is dead (daemon_restart)
        self.ticks = 0
        self.tick_times_max_gap = 0.0
        self._last_tick = 0.0
        self.last_good_sample = 0.0

    def _new_engine(self) -> Engine | TappedEngine:
        engine = Engine(self.config)
        if self.recorder is None:
            return engine
        return TappedEngine(engine, self.recorder, lambda: self.clock_t)

    def record(self, events: list[Event]) -> None:
        """Keep only this tick's events (an hour of traces would look like a leak)."""
        self.new_events = events
        self.k += 1

    # -- faults -------------------------------------------------------------------------

    def start_fault(self, kind: str) -> None:
        self.fault, self.fault_t0 = kind, self.t
        self.actions, self.fault_events = [], []
        self.airborne_at_fault = self.robots[ROBOT].airborne
        self.flight_at_fault = self.robots[ROBOT].flight_state
        if kind == "imu_disconnect":
            self.engine.on_imu_link(USER, LinkStatus(LinkState.DISCONNECTED, detail="soak"))
        elif kind == "robot_restart":
            self.engine.on_robot_link(ROBOT, LinkStatus(LinkState.DISCONNECTED, detail="soak"))
        elif kind == "daemon_restart":
            self.down = True
        elif kind == "disk_full":
            sink = _EventSink()
            side = Recorder(_FullDisk(4000), flush_s=0.0, engine_config=self.config, scene_hz=0.1)
            side.start(sink)
            self.side = (side, sink)

    def end_fault(self) -> None:
        kind = self.fault
        if kind == "imu_disconnect":
            self.engine.on_imu_link(USER, LinkStatus(LinkState.CONNECTED))
        elif kind == "robot_restart":
            self.engine.on_robot_link(ROBOT, LinkStatus(LinkState.CONNECTED))
        elif kind == "daemon_restart":
            self.engine = self._new_engine()  # a fresh process: knows nothing
            self.engine.on_imu_link(USER, LinkStatus(LinkState.CONNECTED))
            self.engine.on_robot_link(ROBOT, LinkStatus(LinkState.CONNECTED))
            self.down = False
        elif kind == "disk_full" and self.side is not None:
            self.side[0].close()
        self.fault = None

    def _deliver_sample(self, sample: Sample) -> None:
        f, dt = self.fault, self.t - self.fault_t0
        if f in ("imu_disconnect", "imu_silent"):
            return
        if f == "imu_burst_gap":
            if dt >= DURATION[f] - 0.15:
                return  # the closing gap
            self.burst.append(sample)
            if len(self.burst) < 4:
                return
            burst, self.burst = self.burst, []
            for s in burst:
                self._feed(s)
            return
        if f == "imu_jump" and (dt < 1e-9 or 0.5 <= dt):
            sample = Sample(sample.t, _yawed(sample.q, 150.0), sample.accel, sample.gyro)
        self._feed(sample)

    def _feed(self, sample: Sample) -> None:
        self.samples_produced += 1
        self.engine.on_sample(USER, sample)

    def step(self) -> None:
        """One 50 Hz tick with the active fault applied."""
        t = self.t
        self.clock_t = t
        for ev in self.person.button_events(t):
            if not self.down:
                self.engine.on_button(USER, ev)
        seen = None if self.watch is None else self.robot_h(self.watch)
        sample = self.person.step(t, seen)
        if not self.down:
            self._deliver_sample(sample)
        f = self.fault
        for name, robot in self.robots.items():
            pose = robot.step(t)
            if self.down or f in ("robot_silent", "robot_restart"):
                continue
            if f == "robot_loss" and self.rng.random() < 0.3:
                continue
            self.engine.on_pose(name, pose)
            self.engine.on_flight_state(name, robot.flight_state)
        if self.down or f == "stalled_loop":
            self.record([])
            return
        gap = t - self._last_tick
        self.tick_times_max_gap = max(self.tick_times_max_gap, gap) if self.ticks else 0.0
        self._last_tick = t
        self.ticks += 1
        actions = self.engine.tick(t)
        if f == "robot_loss":
            actions = [
                a for a in actions if not (isinstance(a, SendSetpoint) and self.rng.random() < 0.3)
            ]
        self.actions.extend((t, a) for a in actions)
        self.fault_events.extend(events := self.engine.drain_events())
        self.dispatch(actions)
        self.events_produced += len(events)
        if self.side is not None and self.fault == "disk_full":
            side = self.side[0]
            side.on_tick(t, lambda: self.engine.snapshot(t), actions)
            side.on_events(events)
        self.record(events)


class Participant:
    """Repeats sessions: take off, engage by pointing, steer to targets, land by command."""

    def __init__(self, world: SoakWorld) -> None:
        self.w = world
        self.next_press = 0.0
        self.following_since: float | None = None
        self.sessions = 0
        self.engaged_this_session = False
        self.target_i = 0
        self.selecting_since: float | None = None
        self.operator_engagements = 0

    def _press(self) -> None:
        if self.w.t >= self.next_press:
            self.w.person.press(self.w.t)
            self.next_press = self.w.t + 1.5

    def update(self) -> None:
        w = self.w
        if w.down:
            return
        robot, user = w.state(ROBOT), w.user_state()
        if robot == "landed":
            if self.engaged_this_session:
                self.sessions += 1
                self.engaged_this_session = False
            w.robots[ROBOT].battery_fraction = 1.0  # a fresh battery between sessions
            if user in ("idle", "ready"):
                w.watch = None
                w.person.point_at(np.array([2.5, 0.0, 0.5]), feedback=False)
                self._press()
            return
        if user == "following":
            if self.following_since is None:
                self.following_since = w.t
                self.engaged_this_session = True
            target = TARGETS[int((w.t - self.following_since) / 4.0) % len(TARGETS)]
            w.watch = ROBOT
            w.person.point_at(np.array(target), feedback=True)
            if w.t - self.following_since > FOLLOW_S:
                try:
                    w.engine.command("land", {"robot": ROBOT}, w.t)
                except ValueError:
                    log.debug("land refused", exc_info=True)
            return
        self.following_since = None
        w.watch = None
        w.person.point_at(w.robot_h(ROBOT), feedback=False)
        if user in ("idle", "ready") and robot in ("autonomous", "hold"):
            self._press()  # start the interaction: select by pointing
        if user != "selecting":
            self.selecting_since = None
        elif self.selecting_since is None:
            self.selecting_since = w.t
        elif w.t - self.selecting_since > SELECT_GIVE_UP_S:
            # The simulated person keeps their pointing bias (no visual correction while
            # selecting); where it exceeds the engage cone the operator engages instead.
            self.selecting_since = None
            try:
                w.engine.command("engage", {"robot": ROBOT}, w.t)
                self.operator_engagements += 1
            except ValueError:
                log.debug("engage refused", exc_info=True)


def _check(world: SoakWorld, kind: str, t0: float, t1: float, was_following: bool) -> dict:
    """Did the system handle fault `kind` (between t0 and t1, actions since t0)?"""
    acts = world.actions
    ok, detail = True, ""
    cfg = world.config
    if kind in IMU_FAULTS and was_following:
        hovers = [t for t, a in acts if isinstance(a, Hover) and t >= t0]
        limit = cfg.safety.stale_timeout_s + 1.0 / cfg.tick_hz + 1e-6
        if kind == "imu_jump":
            ok = any(t <= t0 + 0.5 + 2.0 / cfg.tick_hz for t in hovers)  # at the confirmed jump
        elif kind == "imu_burst_gap":
            ok = any(t <= t1 + 1e-6 for t in hovers if t >= t1 - 0.15)  # at the closing gap
        else:
            ok = bool(hovers) and hovers[0] - t0 <= limit
        detail = f"hover at {hovers[0] - t0:.3f} s" if hovers else "no hover"
    elif kind in ("robot_silent", "robot_restart") and world.airborne_at_fault:
        kinds = [e.kind for e in world.fault_events]
        ok = "robot_lost" in kinds and "link_restored" in kinds
        detail = "lost and restored" if ok else f"events: {sorted(set(kinds))}"
    elif kind == "daemon_restart":
        if str(world.flight_at_fault) in ("flying", "taking_off"):  # in the air at the kill
            after = [(t, a) for t, a in acts if t1 - 1e-9 <= t <= t1 + 2.0]
            ok = any(isinstance(a, Hover) for _, a in after) and not any(
                isinstance(a, Takeoff) for _, a in after
            )
            detail = "adopted in hover" if ok else "not adopted / sent a takeoff"
    elif kind == "disk_full":
        side = world.side
        reported = side is not None and any(k == "recording_failed" for k, _ in side[1].events)
        ok = reported
        detail = "recording_failed reported" if reported else "no report"
        world.side = None
    return {"kind": kind, "t": round(t0, 2), "ok": ok, "detail": detail}


def _count_recorded(path: Path) -> dict[str, int]:
    """Messages per topic in an MCAP file (undecoded; an hour holds millions)."""
    from mcap.records import Channel
    from mcap.records import Message as McapMessage
    from mcap.stream_reader import StreamReader

    channels: dict[int, str] = {}
    counts: dict[str, int] = {}
    with path.open("rb") as fh:
        for r in StreamReader(fh, skip_magic=False).records:
            if isinstance(r, McapMessage):
                topic = channels.get(r.channel_id, "?")
                counts[topic] = counts.get(topic, 0) + 1
            elif isinstance(r, Channel):
                channels[r.id] = r.topic
    return counts


def run(minutes: float, out: Path, seed: int = 0, trace_memory: bool = False) -> dict:
    """Run the soak for `minutes` of simulated time; returns (and writes) the results."""
    out.mkdir(parents=True, exist_ok=True)
    mcap_path = out / "soak.mcap"
    if mcap_path.exists():
        mcap_path.unlink()
    # Scene at 0.1 Hz (0 trips the recorder's first-tick check), state at 1 Hz: the rest as is.
    recorder = Recorder(mcap_path, flush_s=1.0, scene_hz=0.1, state_hz=1.0, wall=time.monotonic)
    world = SoakWorld(seed, recorder)
    recorder.engine_config = world.config
    recorder.start(_EventSink())
    person = Participant(world)
    duration = minutes * 60.0
    steps = int(round(duration * scenarios.TICK_HZ))
    faults: list[dict] = []
    pending: list[list] = []  # [kind, t0, t1, following at the fault's key moment]
    unhealthy: list[dict] = []
    next_fault = FIRST_FAULT_S
    fault_i = 0
    mem0 = None
    wall0 = time.perf_counter()
    for _ in range(steps):
        t = world.t
        if mem0 is None and t >= min(60.0, duration / 2):
            gc.collect()
            if trace_memory:
                tracemalloc.start()
            mem0 = {"t": t, "rss_kib": _rss_kib()}
        if world.fault is None and t >= next_fault:
            kind = FAULTS[fault_i % len(FAULTS)]
            fault_i += 1
            world.start_fault(kind)
            pending.append([kind, t, t + DURATION[kind], None])
            next_fault += FAULT_PERIOD_S
        elif world.fault is not None and t >= world.fault_t0 + DURATION[world.fault]:
            world.end_fault()
        for p in pending:  # was the user in control when the fault bit?
            if p[3] is None and world.t >= p[1] + KEY_MOMENT.get(p[0], 0.0) - 1e-9:
                p[3] = world.user_state() == "following"
        world.step()
        person.update()
        while pending and world.t >= pending[0][2] + RECOVERY_S:
            kind, t0, t1, following = pending.pop(0)
            res = _check(world, kind, t0, t1, following)
            state = world.state(ROBOT)
            res["robot_after"] = state
            if state in ("lost", "emergency"):
                res["ok"] = False
                unhealthy.append(res)
            faults.append(res)
    wall = time.perf_counter() - wall0
    gc.collect()
    mem1 = {"t": world.t, "rss_kib": _rss_kib()}
    if trace_memory and tracemalloc.is_tracing():
        current, peak = tracemalloc.get_traced_memory()
        mem1["tracemalloc_growth_kib"] = current // 1024
        mem1["tracemalloc_peak_kib"] = peak // 1024
        tracemalloc.stop()
    recorder.close()
    counts = _count_recorded(mcap_path)
    recorded_samples = counts.get(f"/imu/{USER}/sample", 0)
    recorded_events = counts.get("/events", 0)
    by_kind: dict[str, dict[str, int]] = {}
    for f in faults:
        d = by_kind.setdefault(f["kind"], {"injected": 0, "survived": 0})
        d["injected"] += 1
        d["survived"] += int(f["ok"])
    result = {
        "simulated_s": round(world.t, 2),
        "wall_s": round(wall, 1),
        "speedup": round(world.t / wall, 1) if wall > 0 else None,
        "ticks": world.ticks,
        "sessions_completed": person.sessions,
        "operator_engagements": person.operator_engagements,
        "faults_injected": len(faults),
        "faults_survived": sum(int(f["ok"]) for f in faults),
        "faults_by_kind": by_kind,
        "failed_faults": [f for f in faults if not f["ok"]],
        "samples_produced": world.samples_produced,
        "samples_recorded": recorded_samples,
        "events_produced": world.events_produced,
        "events_recorded": recorded_events,
        "lost_samples": world.samples_produced - recorded_samples,
        "lost_events": world.events_produced - recorded_events,
        "recording_errors": recorder.errors,
        "recording_bytes": mcap_path.stat().st_size,
        "memory_start": mem0,
        "memory_end": mem1,
        "rss_growth_kib": None if mem0 is None else mem1["rss_kib"] - mem0["rss_kib"],
    }
    (out / "soak.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


def main() -> None:
    """Command line: see the module docstring."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0, help="simulated minutes (60)")
    ap.add_argument("--out", type=Path, default=Path("results"), help="output folder")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tracemalloc", action="store_true", help="also trace Python allocations")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    res = run(args.minutes, args.out, args.seed, args.tracemalloc)
    keys = (
        "simulated_s",
        "wall_s",
        "speedup",
        "sessions_completed",
        "faults_injected",
        "faults_survived",
        "samples_produced",
        "samples_recorded",
        "events_produced",
        "events_recorded",
        "rss_growth_kib",
    )
    for k in keys:
        print(f"{k:>20}: {res[k]}")
    print(f"{'faults_by_kind':>20}: {json.dumps(res['faults_by_kind'])}")
    print(f"{'memory':>20}: start {res['memory_start']}, end {res['memory_end']}")
    for f in res["failed_faults"]:
        print(f"  FAILED {f}")
    print(f"wrote {args.out / 'soak.json'}")


if __name__ == "__main__":
    main()
