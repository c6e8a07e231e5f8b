"""The Supervisor: devices as tasks, fixed-rate tick, dispatch, crash restart, clean stop."""

from __future__ import annotations

import asyncio
import os
import signal
import time

import pytest

from pointd.core.actions import Hover, Jump, Land, SendSetpoint, Takeoff, Vibrate
from pointd.core.engine import Engine
from pointd.core.types import (
    Battery,
    FlightState,
    Haptic,
    Led,
    LinkState,
    LinkStatus,
    Pose,
    Sample,
    Setpoint,
)
from pointd.runtime import daemon as daemon_mod
from pointd.runtime.config import parse_config
from pointd.runtime.daemon import Supervisor
from pointd.runtime.devices import DeviceError, ImuSource, Robot
from pointd.runtime.sdnotify import Notifier


class FakeImu:
    """An ImuSource streaming a fixed forward-pointing orientation at `rate_hz`."""

    def __init__(self, name: str, rate_hz: float = 100.0, crash_first: int = 0) -> None:
        self.name = name
        self.rate_hz = rate_hz
        self.crash_first = crash_first
        self.runs = 0
        self.samples = 0
        self.vibrations: list[Haptic] = []
        self.leds: list[Led] = []

    async def run(self, sink) -> None:
        self.runs += 1
        if self.runs <= self.crash_first:
            raise OSError("radio fell off")
        sink.on_link(LinkStatus(LinkState.CONNECTED))
        sink.on_battery(Battery(0.9))
        while True:
            sink.on_sample(Sample(time.monotonic(), (1.0, 0.0, 0.0, 0.0)))
            self.samples += 1
            await asyncio.sleep(1.0 / self.rate_hz)

    async def set_led(self, led: Led) -> None:
        self.leds.append(led)

    async def vibrate(self, haptic: Haptic) -> None:
        self.vibrations.append(haptic)


class FakeRobot:
    """A Robot whose flight state follows its commands; records every call."""

    def __init__(self, name: str, fail: tuple[str, ...] = ()) -> None:
        self.name = name
        self.fail = fail
        self.calls: list[tuple] = []
        self.flight = FlightState.LANDED
        self.sink = None
        self.setpoints: list[Setpoint] = []

    async def run(self, sink) -> None:
        self.sink = sink
        sink.on_link(LinkStatus(LinkState.CONNECTED, quality=1.0))
        sink.on_flight_state(self.flight)
        while True:
            sink.on_pose(Pose(time.monotonic(), (0.0, 0.0, 1.0 if self._up() else 0.0)))
            await asyncio.sleep(0.02)

    def _up(self) -> bool:
        return self.flight in (FlightState.FLYING, FlightState.TAKING_OFF)

    def _set(self, state: FlightState) -> None:
        self.flight = state
        if self.sink is not None:
            self.sink.on_flight_state(state)

    async def _cmd(self, name: str, *args: object) -> None:
        self.calls.append((name, *args))
        await asyncio.sleep(0.01)
        if name in self.fail:
            raise DeviceError(f"{name} refused by the vehicle")

    async def takeoff(self, height: float) -> None:
        await self._cmd("takeoff", height)
        self._set(FlightState.FLYING)

    async def land(self) -> None:
        await self._cmd("land")
        self._set(FlightState.LANDED)

    def send_setpoint(self, setpoint: Setpoint) -> None:
        self.setpoints.append(setpoint)

    async def hover(self) -> None:
        await self._cmd("hover")

    async def jump(self) -> None:
        await self._cmd("jump")

    async def set_led(self, led: Led) -> None:
        await self._cmd("led", led)

    async def emergency_stop(self) -> None:
        await self._cmd("estop")
        self._set(FlightState.EMERGENCY)


class Recorder:
    """An Observer that keeps what it is given."""

    def __init__(self) -> None:
        self.inputs: list[tuple] = []
        self.ticks: list[float] = []
        self.events: list = []
        self.closed = 0
        self.snapshots = 0

    def on_input(self, t, kind, name, obj) -> None:
        self.inputs.append((t, kind, name, obj))

    def on_tick(self, t, snapshot, actions) -> None:
        self.ticks.append(t)
        if len(self.ticks) % 10 == 1:
            assert snapshot() is snapshot()  # built once per tick, lazily
            self.snapshots += 1

    def on_events(self, events) -> None:
        self.events.extend(events)

    def close(self) -> None:
        self.closed += 1


def make_config(
    on_stop: str = "hover", robots: int = 1, tick_hz: float = 50.0, tick_phase: str = "input"
):
    return parse_config(
        {
            "node": "test",
            "tick_hz": tick_hz,
            "tick_phase": tick_phase,
            "on_stop": on_stop,
            "users": [{"name": "alice", "imu": {"kind": "sim"}}],
            "robots": [
                {"name": f"r{i}", "kind": "sim", "frame": {"x": 2.0}} for i in range(robots)
            ],
        }
    )


def make_supervisor(
    on_stop: str = "hover", robots: int = 1, engine_cls: type | None = None, **kw
) -> Supervisor:
    """Fake devices around the real engine (or `engine_cls`); keywords go to Supervisor."""
    cfg = make_config(on_stop, robots, tick_phase=kw.pop("tick_phase", "input"))
    imus = kw.pop("imus", None) or {"alice": FakeImu("alice")}
    fleet = kw.pop("robots_", None) or {f"r{i}": FakeRobot(f"r{i}") for i in range(robots)}
    kw.setdefault("notifier", Notifier({}))
    if engine_cls is not None:
        kw["engine"] = engine_cls(cfg.engine)
    return Supervisor(cfg, imus=imus, robots=fleet, **kw)


async def run_for(sup: Supervisor, seconds: float) -> int:
    stop = asyncio.Event()
    asyncio.get_running_loop().call_later(seconds, stop.set)
    return await asyncio.wait_for(sup.run(stop), seconds + 10)


def test_fakes_satisfy_the_protocols():
    assert isinstance(FakeImu("a"), ImuSource) and isinstance(FakeRobot("r"), Robot)


async def test_runs_ticks_feeds_engine_and_stops_cleanly():
    rec = Recorder()
    sup = make_supervisor(observers=[rec])
    code = await run_for(sup, 0.5)
    assert code == 0
    assert 15 <= sup.ticks <= 27, sup.ticks  # 50 Hz for 0.5 s (slots skipped under load)
    kinds = {k for _, k, _, _ in rec.inputs}
    assert {"sample", "imu_link", "imu_battery", "pose", "flight_state", "robot_link"} <= kinds
    snap = sup.engine.snapshot(time.monotonic())
    assert snap["users"]["alice"]["ray"] is not None  # samples reached the engine
    assert rec.closed == 1 and rec.snapshots >= 2
    assert not sup.running
    assert all(t.done() for t in sup._device_tasks) and not sup._tasks


async def test_takeoff_command_dispatches_and_stop_lands_robots_in_the_air():
    rec = Recorder()
    sup = make_supervisor(on_stop="land", observers=[rec])
    robot = sup.robots["r0"]
    stop = asyncio.Event()
    task = asyncio.create_task(sup.run(stop))
    await asyncio.sleep(0.15)
    reply = sup.command("takeoff", {"robot": "r0"})
    assert reply["ok"] and reply["robot"] == "r0"
    for _ in range(50):
        await asyncio.sleep(0.02)
        if robot.flight == FlightState.FLYING:
            break
    assert robot.calls[0] == ("takeoff", 1.0)
    status = sup.command("status", {})
    assert status["daemon"]["running"] and status["daemon"]["ticks"] > 0
    stop.set()
    assert await asyncio.wait_for(task, 10) == 0
    moves = [c for c in robot.calls if c[0] != "led"]
    assert moves[-1] == ("land",)  # executed and awaited before run() returned
    assert robot.flight == FlightState.LANDED
    assert any(e.kind == "shutdown" for e in rec.events)


async def test_stop_hovers_when_configured():
    sup = make_supervisor(on_stop="hover")
    robot = sup.robots["r0"]
    stop = asyncio.Event()
    task = asyncio.create_task(sup.run(stop))
    await asyncio.sleep(0.1)
    sup.command("takeoff", {"robot": "r0"})
    await asyncio.sleep(0.2)
    stop.set()
    assert await asyncio.wait_for(task, 10) == 0
    moves = [c for c in robot.calls if c[0] != "led"]
    assert moves == [("takeoff", 1.0), ("hover",)] and robot.flight == FlightState.FLYING


async def test_sigterm_stops_with_exit_code_zero():
    sup = make_supervisor()
    task = asyncio.create_task(sup.run())
    for _ in range(100):
        await asyncio.sleep(0.01)
        if sup.running:
            break
    assert sup.running
    os.kill(os.getpid(), signal.SIGTERM)
    assert await asyncio.wait_for(task, 10) == 0
    assert sup.ticks > 0


async def test_crashing_device_is_reported_and_restarted(monkeypatch):
    monkeypatch.setattr(daemon_mod, "BACKOFF_INITIAL_S", 0.05)
    rec = Recorder()
    imu = FakeImu("alice", crash_first=2)
    sup = make_supervisor(imus={"alice": imu}, observers=[rec])
    assert await run_for(sup, 0.6) == 0
    assert imu.runs == 3 and imu.samples > 10  # crashed twice (0.05 s, 0.1 s backoff), then ran
    crashes = [e for e in rec.events if e.kind == "device_crashed"]
    assert len(crashes) == 2 and crashes[0].data["device"] == "alice"
    assert "radio fell off" in crashes[0].data["error"]
    links = [o for _, k, n, o in rec.inputs if k == "imu_link"]
    assert links[0].state == LinkState.DISCONNECTED and links[-1].state == LinkState.CONNECTED
    assert sup.ticks >= 20  # the tick never stopped


async def test_dispatch_routes_actions_and_turns_device_errors_into_events():
    rec = Recorder()
    robot = FakeRobot("r0", fail=("jump",))
    sup = make_supervisor(robots_={"r0": robot}, observers=[rec])
    stop = asyncio.Event()
    task = asyncio.create_task(sup.run(stop))
    await asyncio.sleep(0.05)
    sp = Setpoint(0.0, (1.0, 2.0, 1.0))
    assert sup.dispatch(SendSetpoint("r0", sp)) is None  # synchronous hand-over
    assert robot.setpoints[-1] is sp
    jump = sup.dispatch(Jump("r0"))
    buzz = sup.dispatch(Vibrate("alice", Haptic(50, 200)))
    assert sup.dispatch(Hover("nobody")) is None  # unknown device: ignored, never raises
    await asyncio.gather(jump, buzz, return_exceptions=True)
    assert sup.imus["alice"].vibrations == [Haptic(50, 200)]
    await asyncio.sleep(0.1)
    stop.set()
    assert await asyncio.wait_for(task, 10) == 0
    failed = [e for e in rec.events if e.kind == "action_failed"]
    assert len(failed) == 1
    assert failed[0].data == {
        "action": "Jump",
        "device": "r0",
        "error": "DeviceError: jump refused by the vehicle",
    }


class SlowEngine(Engine):
    """The real engine with an occasional long tick (to exercise overrun handling)."""

    def __init__(self, config, slow_every: int, slow_s: float) -> None:
        super().__init__(config)
        self.n = 0
        self.slow_every, self.slow_s = slow_every, slow_s

    def tick(self, t):
        self.n += 1
        if self.n % self.slow_every == 0:
            time.sleep(self.slow_s)
        return super().tick(t)


async def test_tick_schedule_is_drift_free_and_skips_missed_slots():
    rec = Recorder()

    def slow(config):
        return SlowEngine(config, slow_every=20, slow_s=0.05)

    sup = make_supervisor(engine_cls=slow, tick_phase="free", observers=[rec])
    assert await run_for(sup, 1.2) == 0
    t = rec.ticks
    period = 0.02
    # ticks sit on the absolute grid start + k * period (no accumulated drift); the median, as
    # a loaded machine delays single ticks (the schedule itself is checked exactly below)
    phase = [((ti - t[0]) / period) % 1.0 for ti in t]
    off = sorted(min(p, 1 - p) * period for p in phase)
    assert off[len(off) // 2] < 0.005, off
    assert sup.overruns >= 2  # the 50 ms ticks skipped slots instead of bunching up
    gaps = sorted(b - a for a, b in zip(t, t[1:], strict=False))
    assert gaps[len(gaps) // 10] > 0.01, gaps  # no burst of catch-up ticks


def test_skip_missed_keeps_the_grid_and_never_bunches():
    from pointd.runtime.daemon import skip_missed

    assert skip_missed(1.0, 0.99, 0.02) == (0, 1.0)  # on time: nothing skipped
    assert skip_missed(1.0, 1.0, 0.02) == (0, 1.0)
    missed, nxt = skip_missed(1.0, 1.05, 0.02)  # a 50 ms tick: slots 1.00, 1.02, 1.04 missed
    assert missed == 3 and nxt == pytest.approx(1.06)
    period, start, deadline, now, k = 0.02, 0.0, 0.02, 0.0, 1
    for work in [0.001, 0.05, 0.0, 0.033, 0.019, 0.2, 0.0]:  # tick durations
        now = max(now, deadline) + work
        missed, deadline = skip_missed(deadline, now, period)
        k += missed
        assert deadline >= now and deadline - now <= period + 1e-12  # next slot, not a burst
        assert (deadline - start) / period == pytest.approx(round((deadline - start) / period))
        deadline += period
        k += 1


async def test_failing_engine_tick_is_counted_not_fatal():
    class Broken(Engine):
        def tick(self, t):
            raise RuntimeError("bug")

    sup = make_supervisor(engine_cls=Broken)
    assert await run_for(sup, 0.2) == 0
    assert sup.ticks == 0 and sup.tick_errors >= 8


def test_unknown_device_names_are_refused():
    cfg = make_config()
    with pytest.raises(ValueError, match="not in the config"):
        Supervisor(cfg, imus={"mallory": FakeImu("mallory")}, robots={})


async def test_shutdown_actions_time_out(monkeypatch):
    monkeypatch.setattr(daemon_mod, "SHUTDOWN_TIMEOUT_S", 0.1)

    class StuckRobot(FakeRobot):
        async def hover(self) -> None:
            await asyncio.sleep(30)

    class HoverAll(Engine):
        def shutdown(self, t):
            return [Hover("r0"), Takeoff("nobody", 1.0), Land("r0")]

    sup = make_supervisor(engine_cls=HoverAll, robots_={"r0": StuckRobot("r0")})
    t0 = time.monotonic()
    assert await run_for(sup, 0.1) == 0
    assert time.monotonic() - t0 < 2.0
    assert sup.robots["r0"].calls[-1] == ("land",)


def _simulate_lock(imu_period: float, imu_phase: float, ticks: int = 400, jitter: float = 0.0):
    """Drive PhaseLock with a synthetic IMU stream; returns the sample age at each deadline."""
    import random

    rnd = random.Random(1)
    lock = daemon_mod.PhaseLock(0.02)
    offset, ages, next_sample = 0.0, [], imu_phase
    for k in range(1, ticks + 1):
        deadline = k * 0.02 + offset
        while next_sample <= deadline:  # samples that arrived before this tick ran
            lock.on_arrival(next_sample + rnd.uniform(0, jitter))
            next_sample += imu_period
        ages.append(deadline - lock.last_arrival)
        shift = lock.correction(deadline + 0.02)
        assert abs(shift) <= lock.max_step + 1e-12  # slews, never jumps
        offset += shift
    return lock, ages


@pytest.mark.parametrize("imu_period", [0.02, 0.01])
@pytest.mark.parametrize("phase", [0.0005, 0.0073, 0.0195])
def test_phase_lock_converges_to_just_after_the_sample(imu_period, phase):
    lock, ages = _simulate_lock(imu_period, phase)
    assert max(ages[-100:]) < lock.margin + 0.0005, ages[-5:]
    assert min(ages[-100:]) > lock.margin - 0.0005


def test_phase_lock_tolerates_arrival_jitter_and_stale_streams():
    lock, ages = _simulate_lock(0.02, 0.011, jitter=0.001)
    assert sorted(ages[-100:])[90] < 0.004  # most ticks see a sample < 4 ms old
    assert lock.correction(lock.last_arrival + 1.0) == 0.0  # stale: leave the phase alone
    assert daemon_mod.PhaseLock(0.02).correction(5.0) == 0.0  # no stream yet


async def test_tick_phase_free_disables_the_lock():
    cfg = parse_config({"tick_phase": "free", "users": [{"name": "alice", "imu": {"kind": "sim"}}]})
    sup = Supervisor(cfg, imus={"alice": FakeImu("alice")}, robots={}, notifier=Notifier({}))
    assert sup.phase_lock is None
    assert make_supervisor().phase_lock is not None


async def test_observers_may_tap_commands():
    class Tap(Recorder):
        def __init__(self):
            super().__init__()
            self.commands = []

        def on_command(self, t, name, args):
            self.commands.append((name, args))

    tap = Tap()
    sup = make_supervisor(observers=[tap])
    stop = asyncio.Event()
    task = asyncio.create_task(sup.run(stop))
    await asyncio.sleep(0.05)
    sup.command("status", {})
    sup.command("takeoff", {"robot": "r0"})
    with pytest.raises(ValueError):
        sup.command("land", {"robot": "nope"})
    stop.set()
    assert await asyncio.wait_for(task, 10) == 0
    assert tap.commands == [("takeoff", {"robot": "r0"}), ("land", {"robot": "nope"})]


async def test_garbage_is_collected_right_after_ticks_not_inside_callbacks():
    """While the daemon runs, the collector runs only right after a tick (an automatic one
    inside a device callback or the tick delayed the next tick by milliseconds), cyclic
    garbage is still reclaimed, and automatic collection is back after the run."""
    import gc
    import weakref

    class Cycle:
        pass

    in_tick = [False]
    starts: list[bool] = []  # for each collection: did it start inside a tick?
    refs: list[weakref.ref] = []

    frozen: list[int] = []

    def hook(t: float, engine: object) -> None:
        frozen.append(gc.get_freeze_count())
        c = Cycle()
        c.me = c  # only the cyclic collector can free this
        refs.append(weakref.ref(c))
        junk = [[] for _ in range(2000)]  # enough live objects to trip an automatic one
        del junk

    sup = make_supervisor(on_tick=hook)
    tick = sup.tick

    def timed_tick(t: float) -> list:
        in_tick[0] = True
        try:
            return tick(t)
        finally:
            in_tick[0] = False

    sup.tick = timed_tick

    def on_gc(phase: str, info: dict) -> None:
        if phase == "start":
            starts.append(in_tick[0])

    gc.callbacks.append(on_gc)
    try:
        assert await run_for(sup, 1.0) == 0
    finally:
        gc.callbacks.remove(on_gc)
    assert gc.isenabled() and gc.get_freeze_count() == 0
    assert min(frozen) > 1000  # what was loaded at start is out of the collector's sight
    assert sup.ticks >= 10 and starts, (sup.ticks, starts)
    assert not any(starts), f"{sum(starts)} of {len(starts)} collections ran inside a tick"
    assert sum(r() is None for r in refs) >= len(refs) - 2  # cycles of past ticks reclaimed


async def test_a_driver_thread_holding_the_gil_delays_the_loop_by_half_a_millisecond_at_most():
    """cflib runs four threads per Crazyflie: while the daemon runs, a thread that holds the
    GIL must hand it back within SWITCH_INTERVAL_S (Python's default lets it keep it 5 ms)."""
    import sys

    before = sys.getswitchinterval()
    seen: list[float] = []
    sup = make_supervisor(on_tick=lambda t, e: seen.append(sys.getswitchinterval()))
    assert await run_for(sup, 0.3) == 0
    assert seen and max(seen) <= daemon_mod.SWITCH_INTERVAL_S <= 0.001
    assert sys.getswitchinterval() == before


def test_older_generations_wait_for_a_tick_with_time_to_spare():
    """A middle or full pass owed after a long tick (little time left before the next one)
    waits for a tick that leaves room for it; the youngest is collected every tick."""
    import gc

    gens: list[int] = []

    def on_gc(phase: str, info: dict) -> None:
        if phase == "start":
            gens.append(info["generation"])

    c = daemon_mod._TickCollector()
    gc.callbacks.append(on_gc)
    try:
        for _ in range(c.FULL - 1):
            c.after_tick(0.0005)  # long ticks: no room for more than the youngest
        assert set(gens) == {0}
        gens.clear()
        c.after_tick(0.0005)  # the full pass falls due, without room
        c.after_tick(0.005)  # room for the middle generation, not for a full pass
        c.after_tick(0.015)  # room for everything: the owed full pass runs
        c.after_tick(0.015)  # nothing owed any more
        assert gens == [0, 1, 2, 0]
    finally:
        gc.callbacks.remove(on_gc)
        c.close()
    assert gc.isenabled()


async def test_a_removed_robot_says_no_more(caplog):
    """A robot that left while running (fleet discovery) is removed with its device task; what
    that task still delivers on its way out (the link going down) is dropped, not a traceback."""
    from pointd.core.settings import RobotSpec
    from tests.peers import wait_until

    sup = make_supervisor()
    stop = asyncio.Event()
    task = asyncio.create_task(sup.run(stop))
    try:
        await wait_until(lambda: sup.running, 10, "the daemon")
        extra = FakeRobot("lab.cf2")
        sup.add_robot(RobotSpec("lab.cf2"), extra)
        await wait_until(lambda: extra.sink is not None, 10, "the added robot's device task")
        await wait_until(lambda: "lab.cf2" in sup.engine.snapshot(sup.clock())["robots"], 10, "it")
        sink = extra.sink
        sup.remove_robot("lab.cf2")
        with caplog.at_level("WARNING"):
            sink.on_link(LinkStatus(LinkState.DISCONNECTED, detail="stopped"))
            sink.on_pose(Pose(time.monotonic(), (0.0, 0.0, 0.0)))
        assert not [r for r in caplog.records if "lab.cf2" in r.getMessage()], caplog.text
        assert "lab.cf2" not in sup.engine.snapshot(sup.clock())["robots"]
    finally:
        stop.set()
        await asyncio.wait_for(task, 30)
