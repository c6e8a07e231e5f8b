"""`pointd sim`: run a scenario in simulated time and report the thesis's metrics.

By default a plain loop steps the simulated person, robots and engine at 50 Hz
as fast as the machine allows (no asyncio); `realtime` paces the same loop at
wall-clock rate for demos. `--config FILE` instead runs the configured devices
(emulated or real robots) under the runtime's async Supervisor, with the
simulated person as the only input, through the same scenario script.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import zenoh

from pointd.core.engine import Engine, EngineConfig, Event
from pointd.core.interaction import to_h
from pointd.record.live import LiveViewError
from pointd.sim import modalities, scenarios
from pointd.sim.person import SimPerson
from pointd.sim.scenarios import PARTICIPANTS, Scenario, World, WorldBase

log = logging.getLogger(__name__)
modalities.register()  # the speech, things and laser scenarios


def _finalize(
    scenario: Scenario, world: World, participant: scenarios.Participant, wall: float
) -> dict:
    result = participant.result()
    return {
        "scenario": scenario.name,
        "description": scenario.description,
        "completed": participant.done and participant.failed is None,
        "failure": participant.failed,
        "sim_time_s": round(world.elapsed(), 3),
        "wall_time_s": round(wall, 3),
        "ticks": world.k,
        "events": len(world.events),
        **result,
    }


def run_scenario(
    name: str,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
    *,
    realtime: bool = False,
    scenario: Scenario | None = None,
    on_step: Callable[[World], None] | None = None,
    record: str | None = None,
    live_port: int | None = None,
) -> dict:
    """Run scenario `name` (or the given `scenario` object) and return its metrics dict.

    `on_step(world)` is called after every tick (tests use it to inject faults).
    `record` writes the session to that MCAP file, `live_port` serves the live 3D view
    (pointd.sim.session.SimSession). Ends when the participant is done or the time limit passes.
    """
    sc = scenario if scenario is not None else scenarios.get(name)
    rec = None
    if record is not None or live_port is not None:  # h10: tap the engine, add ground truth
        from pointd.sim.session import SimSession

        rec = SimSession(sc, seed, record=record, live_port=live_port)
        progress = rec.tap_progress(progress)
        if rec.live is not None:
            progress(_live_line(rec.live.url, f"--scenario {sc.name}"))
    world = scenarios.WORLDS.get(sc.name, World)(sc, seed=seed, progress=progress)
    if rec is not None:
        rec.attach(world)
    participant = PARTICIPANTS[sc.name](world)
    wall0 = time.perf_counter()
    world.say(f"scenario {sc.name}: {sc.description} (seed {seed})")
    while not participant.done and world.t < sc.time_limit_s:
        world.step()
        if rec is not None:
            rec.after_step()
        participant.update()
        if on_step is not None:
            on_step(world)
        if realtime:
            ahead = world.t - (time.perf_counter() - wall0)
            if ahead > 0:
                time.sleep(ahead)
    if not participant.done:
        world.say(f"time limit of {sc.time_limit_s:.0f} s reached")
    res = _finalize(sc, world, participant, time.perf_counter() - wall0)
    if rec is not None:
        rec.finish(res)
    return res


def _live_line(url: str, layout_args: str) -> str:
    return f"live view: {url} (connect Foxglove or Lichtblick; layout: pointd layout {layout_args})"


def _fmt(v: object, unit: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, float):
        return f"{v:.2f}{unit}"
    return f"{v}{unit}"


def format_report(res: dict) -> str:
    """Human-readable summary of a metrics dict."""
    lines = [f"scenario {res['scenario']}: {'completed' if res['completed'] else 'NOT completed'}"]
    if res.get("failure"):
        lines.append(f"  failure: {res['failure']}")
    lines.append(
        f"  simulated {res['sim_time_s']:.1f} s in {res['wall_time_s']:.2f} s wall "
        f"({res['ticks']} ticks)"
    )
    if "targets_cleared" in res:
        lines.append(f"  targets cleared: {res['targets_cleared']}/{res['targets_total']}")
    if "landings" in res:
        lines.append(f"  landings: {res['landings']}/{res['landings_total']}")
    segs = res.get("segments") or []
    if segs:
        lines.append("  segment  from->to  time to target  length  straight  relative")
        for s in segs:
            lines.append(
                f"  {s['index']:>7}  {s['start']:>4}->{s['end']:<4} {_fmt(s['time_to_target'], ' s'):>14}"
                f"  {_fmt(s['path_length'], ' m'):>6}  {_fmt(s['straight'], ' m'):>8}"
                f"  {_fmt(s['relative_length']):>8}"
            )
            if s.get("landing"):
                le = s["landing"]
                lines.append(
                    f"           landing error {le['error']:.2f} m: radial {le['radial']:+.2f} m, "
                    f"tangential {le['tangential']:+.2f} m"
                )
    summ = res.get("summary") or {}
    for key, label in (
        ("time_to_target_s", "time to target [s]"),
        ("relative_length", "relative length"),
        ("landing_error_m", "landing error [m]"),
        ("landing_radial_abs_m", "  radial |.| [m]"),
        ("landing_tangential_abs_m", "  tangential |.| [m]"),
    ):
        if key in summ and summ[key]["n"]:
            s = summ[key]
            lines.append(f"  {label:<22} median {s['median']:.2f}  mean {s['mean']:.2f}")
    if res.get("landing"):
        le = res["landing"]
        lines.append(
            f"  final landing error {le['error']:.2f} m "
            f"(radial {le['radial']:+.2f}, tangential {le['tangential']:+.2f})"
        )
    if "before_deg" in res:  # the calibrate scenario
        lines.append(
            f"  mean ray-to-robot angle: {res['before_deg']:.1f} deg before calibration, "
            f"{res['after_deg']:.1f} after ({res['held_out_deg']:.1f} on held-out positions), "
            f"{_fmt(res.get('restored_deg'))} deg after the restart"
        )
    if "identified" in res:
        lines.append(
            f"  followed {res['followed']}, identified {res['identified']} "
            f"({'correct' if res['correct'] else 'WRONG'})"
        )
        for key, label in (
            ("time_to_identify_s", "time to identify [s]"),
            ("residual_deg", "residual [deg]"),
            ("head_error_m", "head position error [m]"),
            ("steering_error_m", "steering error [m]"),
        ):
            if key in res:
                lines.append(f"  {label:<26} {_fmt(res[key])}")
    return "\n".join(lines)


def _passed(res: dict) -> bool:
    if not res["completed"]:
        return False
    if "targets_cleared" in res:
        return res["targets_cleared"] == res["targets_total"]
    if "landings" in res:
        return res["landings"] == res["landings_total"]
    if "identified" in res:
        return bool(res["correct"])
    return True


def run_cli(
    scenario: str = "study3d",
    json_out: bool = False,
    realtime: bool = False,
    config_path: str | None = None,
    seed: int = 0,
    record: str | None = None,
    live_port: int | None = None,
    *,
    placement: tuple[float, float, float, float] | None = None,
    bus: bool = False,
) -> int:
    """Entry point of `pointd sim`; returns the exit code (0 = scenario passed).

    Progress lines go to stderr when printing JSON (stdout stays machine-readable),
    to stdout otherwise. Exit 2 for a bad scenario name or config, 1 if the
    scenario did not complete.
    """
    out = sys.stderr if json_out else sys.stdout

    def progress(line: str) -> None:
        print(line, file=out, flush=True)

    if scenario not in scenarios.SCENARIOS:
        print(
            f"pointd sim: unknown scenario {scenario!r} (known: {', '.join(scenarios.SCENARIOS)})",
            file=sys.stderr,
        )
        return 2
    if record is not None and Path(record).exists():
        print(f"pointd sim: {record} exists; not overwriting it", file=sys.stderr)
        return 2
    if config_path is not None:
        try:
            res = run_with_config(
                scenario,
                config_path,
                seed,
                progress,
                realtime=realtime,
                record=record,
                live_port=live_port,
                placement=placement,
                bus=bus,
            )
        except LiveViewError as exc:
            print(f"pointd sim: live view: {exc}", file=sys.stderr)
            return 1
        except (ValueError, OSError) as exc:
            print(f"pointd sim: {exc}", file=sys.stderr)
            return 2
        except zenoh.ZError as exc:  # --bus: the endpoint or socket is taken
            why = str(exc).split(" at ")[0]
            print(f"pointd sim: the bus did not open: {why} (is a daemon already running?)", file=sys.stderr)
            return 1
    elif bus:
        print("pointd sim: --bus needs --config (its [bus] table says where to publish)", file=sys.stderr)
        return 2
    else:
        try:
            res = run_scenario(
                scenario,
                seed=seed,
                progress=progress,
                realtime=realtime or live_port is not None,  # a live view at wall-clock pace
                record=record,
                live_port=live_port,
            )
        except LiveViewError as exc:
            print(f"pointd sim: live view: {exc}", file=sys.stderr)
            return 1
    if json_out:
        from pointd.record.report import tidy_json

        print(json.dumps(tidy_json(res), indent=2, default=str))
    else:
        print(format_report(res))
    return 0 if _passed(res) else 1


class _Seen:
    """A robot as the simulated person perceives it: position history and velocity."""

    def __init__(self) -> None:
        self.history: deque[tuple[float, np.ndarray]] = deque(maxlen=6)

    def add(self, t: float, p: np.ndarray | None) -> None:
        if p is not None:
            self.history.append((t, np.asarray(p, dtype=float)))

    @property
    def velocity(self) -> np.ndarray:
        """Finite-difference velocity over the short history (zero if unknown)."""
        if len(self.history) < 2 or self.history[-1][0] <= self.history[0][0]:
            return np.zeros(3)
        (t0, p0), (t1, p1) = self.history[0], self.history[-1]
        return (p1 - p0) / (t1 - t0)


class LiveWorld(WorldBase):
    """The participant's view of a Supervisor run on configured devices.

    The person sees a robot at its true position when the device is simulated (it knows it),
    else at the reported pose mapped with the configured T_hr. A robot with no configured
    frame (the normal case: the frame is what localization finds) stands at a hidden true
    placement that only the person knows: `placements[name]` if given, else the scenario's
    start position for that robot, with the scenario's yaw, fixed when its first pose arrives.
    The engine must then localize it from motion before the study can go on.
    """

    def __init__(
        self,
        scenario: Scenario,
        user: str,
        engine: Engine,
        person: SimPerson,
        devices: dict[str, object],
        clock: Callable[[], float],
        progress: Callable[[str], None] | None,
        placements: dict[str, tuple[float, float, float, float]] | None = None,
    ) -> None:
        super().__init__(scenario, user, progress)
        self.placements: dict[str, tuple[float, float, float, float]] = dict(placements or {})
        self._announced: set[str] = set()
        self.engine = engine
        self.person = person
        self.devices = devices
        self.clock = clock
        self.robots = {name: _Seen() for name in devices}
        self.t0 = clock()

    @property
    def t(self) -> float:
        """The runtime's clock (time.monotonic): the person and engine share it."""
        return self.clock()

    def robot_h(self, name: str) -> np.ndarray | None:
        """Where the person sees robot `name` (see class docstring)."""
        model = getattr(self.devices.get(name), "robot", None)
        if model is not None and hasattr(model, "true_position_h"):
            return np.asarray(model.true_position_h, dtype=float)
        track = self.engine.core.robots[name]
        p = track.position_r()
        if p is None:
            return None
        frame = track.spec.frame if track.spec.frame is not None else self.true_frame(name, p)
        return to_h(tuple(frame), p)

    def true_frame(self, name: str, first_p_r: np.ndarray) -> tuple[float, float, float, float]:
        """The hidden placement T_hr of a robot without a configured frame (class docstring)."""
        if name not in self.placements:
            setup = next(r for r in self.scenario.robots if r.name == name)
            yaw = float(setup.frame[3])
            start = np.asarray(setup.start_h, dtype=float)
            c, s = math.cos(yaw), math.sin(yaw)
            p = np.asarray(first_p_r, dtype=float)
            rotated = np.array([c * p[0] - s * p[1], s * p[0] + c * p[1], p[2]])
            x, y, _ = start - rotated
            self.placements[name] = (float(x), float(y), 0.0, yaw)
        frame = self.placements[name]
        if name not in self._announced:
            self._announced.add(name)
            self.say(
                f"{name} has no configured frame: it stands at a placement hidden from the engine "
                f"({frame[0]:.2f}, {frame[1]:.2f} m, {math.degrees(frame[3]):.0f} deg); "
                "it must be localized from motion"
            )
        return frame

    def on_tick(self, events: list[Event]) -> None:
        """Called once per runtime tick with that tick's events."""
        for name, seen in self.robots.items():
            seen.add(self.t, self.robot_h(name))
        self.record(events)


class _EventTap:
    """A Supervisor observer that hands each tick's events to the live world."""

    def __init__(self) -> None:
        self.pending: list[Event] = []

    def on_input(self, t: float, kind: str, name: str, obj: object) -> None:
        """Raw inputs are not needed here."""

    def on_tick(self, t: float, snapshot: Callable[[], dict], actions: list) -> None:
        """Nothing to do per tick; events arrive in `on_events`."""

    def on_events(self, events: list[Event]) -> None:
        """Collect this tick's events."""
        self.pending.extend(events)

    def close(self) -> None:
        """Nothing to release."""


def _map_scenario(sc: Scenario, robot_names: tuple[str, ...]) -> Scenario:
    """The scenario with its robots renamed, in order, to the configured ones."""
    if len(robot_names) < len(sc.robots):
        raise ValueError(
            f"scenario {sc.name} needs {len(sc.robots)} robot(s); the config has {len(robot_names)}"
        )
    names = dict(zip((r.name for r in sc.robots), robot_names, strict=False))
    robots = tuple(replace(r, name=names[r.name]) for r in sc.robots)
    follow = names.get(sc.follow) if sc.follow else None
    return scenarios.with_overrides(sc, robots=robots, follow=follow)


def _scenario_message(sc: Scenario, seed: int, t: float, frames: dict[str, object]) -> dict:
    """The /sim/scenario record of a `--config` run (what `pointd analyze` segments by):
    the scenario's targets and order, with the configured robots' frames."""
    from pointd.sim.session import scenario_record

    msg = scenario_record(sc, seed, t)
    for r in msg["robots"]:
        frame = frames.get(r["name"])
        r["frame"] = None if frame is None else list(frame)
        r["known"] = frame is not None
    return msg


def _record_truth(rec: object, world: LiveWorld) -> None:
    """Each simulated robot's true position, as the plain loop records it."""
    for name, dev in world.devices.items():
        model = getattr(dev, "robot", None)
        if model is not None and hasattr(model, "true_position_h"):
            rec.on_truth(
                world.t, name, model.true_position_h, getattr(model, "true_position", None)
            )


def run_with_config(
    scenario: str,
    config_path: str,
    seed: int,
    progress: Callable[[str], None],
    *,
    realtime: bool = True,
    time_limit_s: float | None = None,
    record: str | None = None,
    live_port: int | None = None,
    placement: tuple[float, float, float, float] | None = None,
    bus: bool = False,
) -> dict:
    """Run the scenario's participant against the configured robots, under the Supervisor.

    The configured devices replace the simulated robots; the first configured user
    becomes the simulated participant (its IMU is the `SimPerson`, whatever the
    config says). The engine uses the config's users, robots, safety and tick rate
    with the scenario's interaction settings. Always wall-clock paced;
    `time_limit_s` overrides the scenario's limit. A robot without a configured `frame`
    stands at a hidden placement (`placement`, T_hr as x, y, z, yaw in radians, else the
    scenario's start position; see LiveWorld) and is localized from motion first. `bus`
    publishes the session on Zenoh as `pointd run` would (the config's [bus]), for dashboards.
    """
    from pointd.runtime.config import load_config
    from pointd.runtime.daemon import Supervisor
    from pointd.sim.devices import SimImu

    config = load_config(config_path)
    if not config.user_names or not config.robot_names:
        raise ValueError(f"{config_path}: needs at least one [[users]] and one [[robots]] table")
    sc = _map_scenario(scenarios.get(scenario), config.robot_names)
    if time_limit_s is not None:
        sc = scenarios.with_overrides(sc, time_limit_s=time_limit_s)
    user = config.user_names[0]
    ec = config.engine
    engine = Engine(
        EngineConfig(
            ec.users, ec.robots, ec.safety, sc.interaction, tick_hz=ec.tick_hz, on_stop=ec.on_stop
        )
    )
    person = SimPerson(sc.true_body, seed=np.random.default_rng(seed), **sc.person)
    tap = _EventTap()
    holder: dict[str, LiveWorld] = {}

    def seen() -> np.ndarray | None:
        w = holder.get("world")
        return None if w is None or w.watch is None else w.robot_h(w.watch)

    imu = SimImu(user, person, ec.tick_hz, robot_position=seen)
    observers: list = [tap]
    rec = None
    if record is not None:  # recording (h10)
        from pointd.record.recorder import Recorder

        meta = {"kind": "sim-config", "scenario": sc.name, "seed": seed, "source": config_path}
        rec = Recorder(record, engine_config=engine.config, metadata=meta, hold_open=True)
        rec.scene.set_markers({t.name: t.position for t in sc.targets})
        observers.append(rec)
    if live_port is not None:  # live view (h10), sharing the recorder's channels if any
        from pointd.record.live import LiveView

        view = LiveView(telemetry=rec, engine_config=engine.config, port=live_port)
        observers.append(view)
        progress(_live_line(view.url, f"--config {config_path}"))
    if bus:
        from pointd.runtime.bus import Bus

        observers.append(Bus.from_config(config))
    sup = Supervisor(config, imus={user: imu}, engine=engine, observers=observers)
    unframed = [r.name for r in ec.robots if r.frame is None]
    placements = {unframed[0]: placement} if placement is not None and unframed else None
    world = LiveWorld(sc, user, engine, person, sup.robots, sup.clock, progress, placements)
    holder["world"] = world
    participant = PARTICIPANTS[sc.name](world)
    stop = asyncio.Event()
    wall0 = time.perf_counter()

    if rec is not None:
        frames = {r.name: r.frame for r in ec.robots}
        rec.log("/sim/scenario", world.t, _scenario_message(sc, seed, world.t, frames))

    def on_tick(t: float, _engine: Engine) -> None:
        events, tap.pending = tap.pending, []
        world.on_tick(events)
        if rec is not None:
            _record_truth(rec, world)
        if not participant.done:
            participant.update()
        if participant.done or world.elapsed() >= sc.time_limit_s:
            stop.set()

    sup.on_tick = on_tick
    world.say(f"scenario {sc.name} on the devices of {config_path} (seed {seed})")
    asyncio.run(sup.run(stop))
    if not participant.done:
        world.say(f"time limit of {sc.time_limit_s:.0f} s reached")
    res = _finalize(sc, world, participant, time.perf_counter() - wall0)
    if rec is not None:  # held open past the Supervisor's close for the metrics
        rec.finish(res)
    return res


def _headline(res: dict) -> tuple[str, float | None]:
    """The one number a scenario is judged by per person (smaller is better)."""
    summ = res.get("summary") or {}
    for key, label in (
        ("restored_deg", "mean angle after calibration and restart [deg]"),
        ("head_error_m", "head position error [m]"),
    ):
        if key in res:
            return label, res[key]
    for key, label in (
        ("landing_error_m", "median landing error [m]"),
        ("time_to_target_s", "median time to target [s]"),
    ):
        if key in summ and summ[key].get("n"):
            return label, summ[key]["median"]
    return "completed", None


def run_people(name: str, seeds: list[int], session_seed: int = 0) -> dict:
    """Scenario `name` once per simulated person (pointd.sim.population): their body, lag,
    wobble, tremor, drift and strap slant, the engine told their height (the calibrate
    scenario keeps the uncalibrated default body). Per-person results and the worst person."""
    from pointd.core.pointing import BodyModel
    from pointd.sim.population import draw_person

    rows = []
    for seed in seeds:
        p = draw_person(seed)
        base = scenarios.get(name)
        model = base.model_body if name == "calibrate" else BodyModel.from_height(
            p.height, p.handedness
        )
        sc = scenarios.with_overrides(base, true_body=p.body, person=p.traits(), model_body=model)
        res = run_scenario(name, seed=session_seed, scenario=sc)
        label, value = _headline(res)
        rows.append({"person": seed, "height": p.height, "lag_s": p.lag_s, "passed": _passed(res),
                     "metric": value, **{k: res.get(k) for k in ("failure", "before_deg")}})
    values = [r["metric"] for r in rows if r["metric"] is not None]
    worst = max(rows, key=lambda r: -math.inf if r["metric"] is None else r["metric"])
    return {
        "scenario": name,
        "metric": _headline(res)[0],
        "people": rows,
        "passed": sum(r["passed"] for r in rows),
        "median": float(np.median(values)) if values else None,
        "p90": float(np.percentile(values, 90)) if values else None,
        "worst": worst,
    }


def run_people_cli(name: str, people: str, json_out: bool = False, seed: int = 0) -> int:
    """`pointd sim SCENARIO --people N`: exit 0 if every person passed."""
    from pointd.sim.population import parse_people

    if name not in scenarios.SCENARIOS:
        print(f"pointd sim: unknown scenario {name!r} (known: {', '.join(scenarios.SCENARIOS)})",
              file=sys.stderr)
        return 2
    try:
        seeds = parse_people(people)
    except ValueError as exc:
        print(f"pointd sim: --people: {exc}", file=sys.stderr)
        return 2
    out = run_people(name, seeds, seed)
    if json_out:
        print(json.dumps(out, indent=2, default=str))
    else:
        print(f"scenario {name}, {len(seeds)} simulated people: {out['metric']}")
        for r in out["people"]:
            print(f"  person {r['person']:>4} ({r['height']:.2f} m, lag {r['lag_s']:.2f} s): "
                  f"{_fmt(r['metric'])}  {'ok' if r['passed'] else 'FAILED ' + str(r['failure'])}")
        w = out["worst"]
        print(f"  median {_fmt(out['median'])}, p90 {_fmt(out['p90'])}, worst person "
              f"{w['person']}: {_fmt(w['metric'])}; passed {out['passed']}/{len(seeds)}")
    return 0 if out["passed"] == len(seeds) else 1
