"""MAVLink driver against the emulated ArduPilot / PX4 vehicle over UDP loopback."""

from __future__ import annotations

import asyncio
import contextlib
import math
import socket
import threading
import time
import tomllib
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mav2

from drivers.mavlink import (
    ClockMap,
    MavlinkRobot,
    create_robot,
    enu_to_ned,
    load_signing_key,
    ned_to_enu,
    yaw_enu_to_ned,
    yaw_ned_to_enu,
)
from pointd.core.types import FlightState, Led, LedMode, LinkState, Setpoint
from pointd.runtime.devices import DeviceError, DeviceTimeout, Robot
from tests.peers import RobotRecorder, wait_until
from tests.peers.mavlink_vehicle import MavlinkVehicle, SikRadio

FAST = {
    "heartbeat_timeout": 1.6,
    "stale_timeout": 0.3,
    "connect_timeout": 2.0,
    "ack_timeout": 0.2,
    "command_retries": 2,
    "takeoff_timeout": 5.0,
    "land_timeout": 5.0,
    "offboard_prestream_s": 0.3,
    "reconnect_max_s": 0.5,
    "max_speed": 2.0,
}


class Flight:
    """A started vehicle, a driver running against it, and the recorder."""

    def __init__(
        self, vehicle: MavlinkVehicle, robot: MavlinkRobot, sink: RobotRecorder, task: asyncio.Task
    ) -> None:
        self.vehicle, self.robot, self.sink, self.task = vehicle, robot, sink, task


async def start(
    autopilot: str = "ardupilot", cfg_autopilot: str = "auto", cfg: dict | None = None, **vehicle_kw
) -> Flight:
    vehicle = MavlinkVehicle(autopilot, **vehicle_kw).start()
    cfg = {
        "name": "m1",
        "kind": "mavlink",
        "uri": vehicle.uri,
        "autopilot": cfg_autopilot,
        **FAST,
        **(cfg or {}),
    }
    robot = create_robot(cfg)
    sink = RobotRecorder()
    task = asyncio.create_task(robot.run(sink))
    flight = Flight(vehicle, robot, sink, task)
    await wait_until(
        lambda: robot.link_state == LinkState.CONNECTED and robot.pose is not None, 3.0, "connect"
    )
    return flight


@contextlib.asynccontextmanager
async def running(uri: str, vehicle: MavlinkVehicle):
    """A connected driver on `uri` for the block; stops it and the vehicle after."""
    robot = create_robot({"name": "m", "kind": "mavlink", "uri": uri, **FAST})
    task = asyncio.create_task(robot.run(RobotRecorder()))
    try:
        await wait_until(lambda: robot.link_state == LinkState.CONNECTED, 3.0, "connect")
        await wait_until(lambda: robot.pose is not None, 2.0, "first pose")
        yield robot
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        vehicle.stop()


async def hop(r, v: MavlinkVehicle, attempts: int = 3) -> tuple[float, float]:
    """(hop height, height change after it) of one `r.jump()`, measured while the setpoints
    kept flowing.

    The vehicle holds its last setpoint, velocity feed-forward included, until the next one
    (as an autopilot does): a hop during which a loaded machine stalled the stream for 0.1 s
    measures the machine, not the driver, so it is measured again, `attempts` times at most.
    """
    gaps = []
    for _ in range(attempts):
        await wait_until(lambda: abs(v.velocity[2]) < 0.01, 10.0, "settled")
        z0, zs = vehicle_enu(v)[2], []
        t0 = time.monotonic()
        jump = asyncio.create_task(r.jump())
        while not jump.done():
            zs.append(vehicle_enu(v)[2])
            await asyncio.sleep(0.01)
        await jump
        t1 = time.monotonic()
        times = [t for t in list(v._setpoint_times) if t0 - 0.05 <= t <= t1]
        gap = max((b - a for a, b in zip(times, times[1:], strict=False)), default=math.inf)
        if gap < 0.1:
            return max(zs) - z0, vehicle_enu(v)[2] - z0
        gaps.append(round(gap, 3))
    raise AssertionError(f"the setpoint stream stalled in every hop (longest gaps {gaps} s)")


async def stop(f: Flight) -> None:
    f.task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await f.task
    f.vehicle.stop()


def vehicle_enu(v: MavlinkVehicle) -> tuple[float, float, float]:
    """The vehicle's true position written independently of the driver: NED -> ENU."""
    n, e, d = v.position
    return (e, n, -d)


# ----------------------------------------------------------------- pure parts
finite = st.floats(-1e4, 1e4, allow_nan=False)


@given(finite, finite, finite)
def test_ned_enu_round_trip_and_axes(x, y, z):
    assert enu_to_ned(ned_to_enu((x, y, z))) == (x, y, z)
    e, n, u = ned_to_enu((x, y, z))
    assert (e, n, u) == (y, x, -z)


@given(st.floats(-10, 10, allow_nan=False))
def test_yaw_conversion_matches_the_vector_conversion(heading):
    """A unit vector at NED heading h maps onto the ENU vector at the converted yaw."""
    v_ned = (math.cos(heading), math.sin(heading), 0.0)
    e, n, _ = ned_to_enu(v_ned)
    yaw = yaw_ned_to_enu(heading)
    assert math.isclose(math.cos(yaw), e, abs_tol=1e-9)
    assert math.isclose(math.sin(yaw), n, abs_tol=1e-9)
    assert -math.pi <= yaw <= math.pi
    back = yaw_enu_to_ned(yaw)
    assert math.isclose(math.cos(back), math.cos(heading), abs_tol=1e-9)
    assert math.isclose(math.sin(back), math.sin(heading), abs_tol=1e-9)


@given(st.lists(st.floats(0.0, 0.05), min_size=5, max_size=60), st.floats(-1e3, 1e3))
def test_clock_map_never_later_than_receive_and_finds_min_delay(jitters, offset):
    cm = ClockMap(drift=0.0)
    base_delay = 0.002
    for i, j in enumerate(jitters):
        dev = i * 0.02
        rx = dev + offset + base_delay + j
        mapped = cm.map(dev, rx)
        assert mapped <= rx + 1e-9
    last_dev = (len(jitters) - 1) * 0.02
    best = min(jitters)
    assert math.isclose(mapped, last_dev + offset + base_delay + best, abs_tol=1e-6)


def test_config_validation(tmp_path):
    ok = {"name": "m", "kind": "mavlink", "uri": "udpout:127.0.0.1:14550"}
    robot = create_robot(ok)
    assert isinstance(robot, Robot)
    assert robot.name == "m"
    with pytest.raises(ValueError, match="speed_limit"):
        create_robot({**ok, "speed_limit": 2})
    with pytest.raises(ValueError, match="autopilot"):
        create_robot({**ok, "autopilot": "inav"})
    with pytest.raises(ValueError, match="uri"):
        create_robot({**ok, "uri": "carrier-pigeon"})
    with pytest.raises(ValueError, match="uri"):
        create_robot({"name": "m", "kind": "mavlink"})
    with pytest.raises(ValueError, match="loop_rate_hz"):
        create_robot({**ok, "loop_rate_hz": "fast"})
    with pytest.raises(ValueError, match="kind"):
        create_robot({**ok, "kind": "bebop"})
    with pytest.raises(ValueError, match="radio_air_kbps"):
        create_robot({**ok, "radio_air_kbps": 0})
    key = tmp_path / "k.key"
    key.write_bytes(b"\x01" * 31)
    with pytest.raises(ValueError, match="signing_key_file"):
        create_robot({**ok, "signing_key_file": str(key)})
    key.write_text("ab" * 32 + "\n")
    assert load_signing_key(str(key)) == b"\xab" * 32
    assert create_robot({**ok, "uri": "/dev/ttyACM0:57600"}).options.uri.endswith("57600")


# ------------------------------------------------------------ against the peer
@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
async def test_connect_detects_autopilot_and_streams_pose_at_loop_rate(autopilot):
    f = await start(autopilot)
    try:
        assert f.robot.autopilot == autopilot
        await asyncio.sleep(0.5)
        n0 = len(f.sink.poses)
        t0 = time.monotonic()
        await asyncio.sleep(1.0)
        rate = (len(f.sink.poses) - n0) / (time.monotonic() - t0)
        assert 40 <= rate <= 60, rate
        ages = [rx - p.t for p, rx in zip(f.sink.poses[-40:], f.sink.pose_rx[-40:], strict=True)]
        assert all(0 <= a < 0.05 for a in ages), ages
        assert f.sink.batteries and f.sink.batteries[-1].volts == pytest.approx(16.8, abs=0.1)
        assert f.robot.flight_state == FlightState.LANDED
        connected = [s for s in f.sink.links if s.state == LinkState.CONNECTED]
        assert connected[-1].quality == pytest.approx(1.0)
        assert connected[-1].latency_ms is not None and connected[-1].latency_ms < 50
        # ask for what this vehicle cannot do yet: a takeoff-less hover / jump is refused
        with pytest.raises(DeviceError):
            await f.robot.hover()
        f.robot.send_setpoint(Setpoint(0.0, (5.0, 5.0, 1.0)))
        assert f.robot.stats["setpoints_ignored"] == 1
        assert f.vehicle.setpoints_received == 0
    finally:
        await stop(f)


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
async def test_takeoff_follow_jump_led_land(autopilot, caplog):
    f = await start(autopilot, cfg_autopilot=autopilot)
    r, v = f.robot, f.vehicle
    try:
        await r.takeoff(1.0)
        assert vehicle_enu(v)[2] >= 0.9
        assert v.mode == ("GUIDED" if autopilot == "ardupilot" else "OFFBOARD")
        if autopilot == "px4":  # setpoints were streaming before the OFFBOARD switch
            assert v.commands[-2][1] == 0 and v.commands[-1][1] == 0
        # follow a target moving on a circle (0.5 m radius, 0.6 rad/s) for 2.5 s
        errors = []
        t0 = time.monotonic()
        while (t := time.monotonic() - t0) < 2.5:
            target = (
                0.5 * math.cos(0.6 * t),
                0.5 * math.sin(0.6 * t),
                1.2 + 0.2 * math.sin(0.6 * t),
            )
            r.send_setpoint(Setpoint(t, target))
            await asyncio.sleep(0.02)
            if t > 1.0:
                pos = vehicle_enu(v)
                errors.append(math.dist(pos, target))
        assert max(errors) < 0.15, max(errors)
        assert v.setpoint_rate(2.0) >= 40
        # the driver's pose agrees with the vehicle's own state
        assert math.dist(r.pose.position, vehicle_enu(v)) < 0.1
        # jump: a few centimetres up, then back
        await r.hover()
        height, back = await hop(r, v)
        assert 0.04 <= height <= 0.12, height
        assert abs(back) < 0.02, back
        # LED: a documented no-op that logs once
        with caplog.at_level("INFO", logger="drivers.mavlink"):
            await r.set_led(Led((255, 0, 0), LedMode.SOLID))
            await r.set_led(Led((0, 255, 0), LedMode.BLINK))
        assert sum("no LED" in rec.message for rec in caplog.records) == 1
        await r.land()
        assert not v.armed and vehicle_enu(v)[2] == 0.0
        await wait_until(lambda: r.flight_state == FlightState.LANDED, 1.0, "landed state")
        assert FlightState.FLYING in f.sink.states and FlightState.LANDING in f.sink.states
    finally:
        await stop(f)


async def test_a_late_jump_phase_holds_the_hop_height(monkeypatch):
    """A busy loop wakes jump() late from its up phase: the feed-forward ends on time anyway,
    so the vehicle holds the hop's height instead of climbing on (was 0.27 m for 0.08 m)."""
    f = await start("ardupilot")
    r, v = f.robot, f.vehicle
    try:
        await r.takeoff(1.0)
        await r.hover()
        real = asyncio.sleep

        async def late(delay, *a, **k):  # the up phase's sleep returns 0.4 s late
            return await real(delay + 0.4 if delay == r.options.jump_up_s else delay, *a, **k)

        monkeypatch.setattr(asyncio, "sleep", late)
        height, _ = await hop(r, v)
        monkeypatch.undo()
        assert 0.04 <= height <= 0.12, height
    finally:
        await stop(f)


@pytest.mark.parametrize(
    "autopilot,result", [("ardupilot", "MAV_RESULT_FAILED"), ("px4", "MAV_RESULT_DENIED")]
)
async def test_arming_refused_by_prearm_check(autopilot, result):
    f = await start(autopilot)
    f.vehicle.prearm_ok = False
    try:
        with pytest.raises(DeviceError, match=result):
            await f.robot.takeoff(1.0)
        assert not f.vehicle.armed
        await asyncio.sleep(0.1)
        n = f.vehicle.setpoints_received
        await asyncio.sleep(0.2)
        assert f.vehicle.setpoints_received == n  # a failed takeoff stops the stream
    finally:
        await stop(f)


async def test_px4_offboard_refused_without_setpoint_stream():
    f = await start("px4")
    try:
        with pytest.raises(
            DeviceError, match="MAV_CMD_DO_SET_MODE refused: MAV_RESULT_TEMPORARILY_REJECTED"
        ):
            await f.robot.set_mode("OFFBOARD")
        assert f.vehicle.mode == "POSCTL"
    finally:
        await stop(f)


async def test_ardupilot_takeoff_above_fence_refused():
    f = await start("ardupilot", fence_alt=2.0)
    try:
        with pytest.raises(DeviceError, match="MAV_CMD_NAV_TAKEOFF refused: MAV_RESULT_DENIED"):
            await f.robot.takeoff(3.0)
        assert vehicle_enu(f.vehicle)[2] == 0.0
    finally:
        await stop(f)


@pytest.mark.parametrize(
    "autopilot,failsafe_modes", [("ardupilot", ("LAND",)), ("px4", ("RTL", "LAND"))]
)
async def test_link_loss_is_a_state_then_failsafe_and_reconnect(autopilot, failsafe_modes):
    # The GCS heartbeat is 1 Hz, so the vehicle's GCS timeout must be well above 1 s (ArduPilot's
    # FS_GCS_TIMEOUT defaults to 5 s, PX4's COM_DL_LOSS_T to 10 s) or it fires while connected.
    f = await start(autopilot, gcs_timeout=2.5)
    r, v = f.robot, f.vehicle
    try:
        await r.takeoff(1.0)
        assert not v.failsafe
        r.send_setpoint(Setpoint(0.0, (0.5, 0.0, 1.0)))
        await asyncio.sleep(0.3)
        v.go_silent()
        await wait_until(lambda: LinkState.STALE in f.sink.link_states(), 10.0, "stale")
        await wait_until(lambda: r.link_state == LinkState.DISCONNECTED, 10.0, "disconnected")
        sent = r.stats["setpoints_sent"]
        await wait_until(lambda: v.failsafe == "gcs loss", 10.0, "vehicle GCS failsafe")
        assert r.stats["setpoints_sent"] == sent  # nothing streamed to a dead link
        assert v.mode in failsafe_modes
        with pytest.raises(DeviceError, match="not connected"):
            await r.land()
        v.go_silent(False)
        await wait_until(lambda: r.link_state == LinkState.CONNECTED, 10.0, "reconnected")
        assert r.stats["reconnects"] >= 1
        await wait_until(
            lambda: r.flight_state in (FlightState.LANDING, FlightState.LANDED), 10.0, "landing"
        )
        assert r.mode in failsafe_modes
        await wait_until(
            lambda: r.flight_state == FlightState.LANDED, 15.0, "landed by the failsafe"
        )
        r.send_setpoint(Setpoint(0.0, (3.0, 3.0, 2.0)))  # old control is gone after the loss
        assert r.stats["setpoints_ignored"] >= 1
    finally:
        await stop(f)


async def test_malformed_frames_dropped_and_counted():
    f = await start("px4")
    try:
        n0 = len(f.sink.poses)
        f.vehicle.send_malformed(5)
        await asyncio.sleep(0.3)
        assert f.robot.stats["malformed_frames"] == 15  # junk, bad CRC, truncated: 5 each
        assert len(f.sink.poses) > n0 + 5  # the stream goes on
        assert not f.task.done()
        assert f.robot.link_state == LinkState.CONNECTED
    finally:
        await stop(f)


async def test_emergency_stop_force_disarms_in_the_air():
    f = await start("px4")
    try:
        await f.robot.takeoff(1.0)
        await f.robot.emergency_stop()
        assert not f.vehicle.armed
        assert f.robot.flight_state == FlightState.EMERGENCY
        assert FlightState.EMERGENCY in f.sink.states
        await wait_until(lambda: vehicle_enu(f.vehicle)[2] == 0.0, 1.0, "vehicle down")
    finally:
        await stop(f)


async def test_signing_vehicle_refuses_unsigned_and_accepts_signed(tmp_path):
    key = bytes(range(32))
    key_file = tmp_path / "mav.key"
    key_file.write_bytes(key)
    v = MavlinkVehicle("ardupilot", signing_key=key).start()
    base = {"kind": "mavlink", "uri": v.uri, **FAST}
    unsigned = create_robot({**base, "name": "unsigned"})
    signed = create_robot({**base, "name": "signed", "signing_key_file": str(key_file)})
    sinks = [RobotRecorder(), RobotRecorder()]
    tasks = [asyncio.create_task(unsigned.run(sinks[0]))]
    try:
        await wait_until(
            lambda: unsigned.link_state == LinkState.CONNECTED, 3.0, "unsigned connect"
        )
        with pytest.raises(DeviceTimeout, match="MAV_CMD_DO_SET_MODE"):
            await unsigned.set_mode("GUIDED")
        assert v.rejected_unsigned >= 3 and v.mode == "STABILIZE"
        tasks[0].cancel()
        tasks.append(asyncio.create_task(signed.run(sinks[1])))
        await wait_until(lambda: signed.link_state == LinkState.CONNECTED, 3.0, "signed connect")
        rejected = v.rejected_unsigned
        await signed.set_mode("GUIDED")
        assert v.mode == "GUIDED"
        await wait_until(lambda: signed.pose is not None, 2.0, "signed pose")
        assert v.rejected_unsigned == rejected
        assert signed.stats["bad_signature"] == 0
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        v.stop()


async def test_no_vehicle_reports_disconnected_and_retries():
    v = MavlinkVehicle("ardupilot")  # bound but never started: nobody answers
    robot = create_robot(
        {"name": "m", "kind": "mavlink", "uri": v.uri, **FAST, "connect_timeout": 0.3}
    )
    sink = RobotRecorder()
    task = asyncio.create_task(robot.run(sink))
    try:
        await wait_until(
            lambda: sink.link_states().count(LinkState.DISCONNECTED) >= 2, 3.0, "retries"
        )
        lost = [s for s in sink.links if s.state == LinkState.DISCONNECTED]
        assert all("no heartbeat" in s.detail for s in lost), lost
        with pytest.raises(DeviceError, match="not connected"):
            await robot.takeoff(1.0)
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        v.stop()


async def test_udpin_listens_and_answers_a_vehicle_that_sends_first():
    """SITL-style: the vehicle sends to the GCS port; the driver listens and replies to it."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    v = MavlinkVehicle("ardupilot", send_to=("127.0.0.1", port)).start()
    async with running(f"udpin:127.0.0.1:{port}", v) as robot:
        await robot.set_mode("GUIDED")
        assert v.mode == "GUIDED"


async def test_short_link_loss_vehicle_holds_and_takeoff_takes_control_back():
    f = await start("ardupilot", gcs_timeout=10.0)
    r, v = f.robot, f.vehicle
    try:
        await r.takeoff(1.0)
        v.go_silent()
        await wait_until(lambda: r.link_state == LinkState.DISCONNECTED, 2.5, "disconnected")
        v.go_silent(False)
        await wait_until(lambda: r.link_state == LinkState.CONNECTED, 3.0, "reconnected")
        await wait_until(lambda: r.flight_state == FlightState.FLYING, 1.0, "flying seen")
        assert v.mode == "GUIDED" and not v.failsafe  # the vehicle held its last target
        r.send_setpoint(Setpoint(0.0, (1.0, 1.0, 1.0)))
        assert r.stats["setpoints_ignored"] == 1  # not in control until asked
        await r.takeoff(1.0)
        r.send_setpoint(Setpoint(0.0, (1.0, 1.0, 1.0)))
        await wait_until(
            lambda: math.dist(vehicle_enu(v), (1.0, 1.0, 1.0)) < 0.05, 2.0, "moved to target"
        )
    finally:
        await stop(f)


def test_daemon_flies_the_vehicle_through_study3d(tmp_path):
    """`pointd sim study3d --config config/mavlink.toml`: Supervisor, engine, simulated person.

    The first 16 s of the 3D study: button takeoff, engagement by pointing (vibration, jump),
    then the participant moves the copter on the horizontal plane over target T1 and switches
    back to the cylinder; at the time limit the daemon's on_stop = "land" lands it. (The whole
    study takes about 75 s wall clock; in 40 s it clears T1 and T2.)
    """
    from pointd.sim.runner import run_with_config
    from pointd.sim.scenarios import study3d

    text = (Path(__file__).parents[1] / "config" / "mavlink.toml").read_text()
    assert "udpout:127.0.0.1:14555" in text
    with MavlinkVehicle("ardupilot") as v:
        cfg = tmp_path / "mavlink.toml"
        cfg.write_text(
            text.replace("udpout:127.0.0.1:14555", v.uri).replace(
                "tcp/127.0.0.1:7448", "tcp/127.0.0.1:0"
            )
        )
        frame = tomllib.loads(text)["robots"][0]["frame"]
        assert frame["yaw_deg"] == 0.0
        t1 = study3d().target("T1").p
        track: list[float] = []  # horizontal distance of the true vehicle from T1, in {H}
        done = threading.Event()

        def watch() -> None:
            while not done.wait(0.05):
                n, e, _ = v.position
                track.append(math.dist((e + frame["x"], n + frame["y"]), (t1[0], t1[1])))

        watcher = threading.Thread(target=watch, daemon=True)
        watcher.start()
        lines: list[str] = []
        try:
            res = run_with_config("study3d", str(cfg), 0, lines.append, time_limit_s=16.0)
        finally:
            done.set()
            watcher.join()
        landed = not v.armed and v.position[2] == 0.0
    log = "\n".join(lines)
    assert res["engaged_at_s"] is not None and res["refusals"] == 0, log
    assert "workspace -> hplane" in log and res["workspace_switches"] >= 2, log
    assert track[0] > 0.4 and min(track) < 0.1, (track[0], min(track), log)  # flown over T1
    assert landed, log  # on_stop = "land"
    assert v.setpoints_received > 40 * 8  # streamed at the loop rate while following


async def test_tcp_link_parses_the_byte_stream():
    """tcp: (SITL's 5760 style): frames split across reads are reassembled, not dropped."""
    v = MavlinkVehicle("px4", transport="tcp")
    v.tcp_chunk = 7  # every frame crosses write boundaries
    v.start()
    async with running(v.uri, v) as robot:
        await robot.set_mode("LOITER")
        assert v.mode == "LOITER"
        await asyncio.sleep(0.3)
        assert robot.stats["malformed_frames"] == 0
        assert robot.stats["rx_messages"] > 20


# ------------------------------------------------- real firmware: airframes, SiK radio, PX4 land
@pytest.mark.parametrize(
    "autopilot,vehicle,boot_mode",
    [
        ("ardupilot", "quadplane", "MANUAL"),
        ("ardupilot", "rover", "MANUAL"),
        ("px4", "rover", "POSCTL"),
    ],
)
async def test_mode_table_follows_the_vehicle_type_and_other_airframes_are_refused(
    autopilot, vehicle, boot_mode
):
    """ArduPilot's mode numbers are per vehicle (Plane/Rover 4 is ACRO/HOLD, Copter's GUIDED):
    the mode is read with the heartbeat type's table, and a vehicle the copter flight flow is
    not for is refused in one line before anything is sent to it."""
    f = await start(autopilot, vehicle=vehicle)
    try:
        await wait_until(lambda: f.robot.mode == boot_mode, 2.0, f"mode {boot_mode}")
        sent = len(f.vehicle.commands)
        with pytest.raises(DeviceError, match="not supported") as err:
            await f.robot.takeoff(1.0)
        assert "\n" not in str(err.value) and "MAV_TYPE_" in str(err.value)
        with pytest.raises(DeviceError, match="not supported"):
            await f.robot.land()
        assert f.vehicle.mode == boot_mode and not f.vehicle.armed
        assert len(f.vehicle.commands) == sent  # nothing reached the vehicle
    finally:
        await stop(f)


async def test_set_mode_by_name_uses_the_quadplane_table():
    f = await start("ardupilot", vehicle="quadplane")
    try:
        await f.robot.set_mode("QHOVER")  # ArduPlane/mode.h: 18 (Copter's 18 is THROW)
        assert f.vehicle.mode == "QHOVER"
        await wait_until(lambda: f.robot.mode == "QHOVER", 2.0, "QHOVER in the heartbeat")
        with pytest.raises(DeviceError, match="no mode 'LAND'"):
            await f.robot.set_mode("LAND")  # a QuadPlane lands in QLAND
        assert f.vehicle.mode == "QHOVER"
    finally:
        await stop(f)


def _sik_dbm(raw: int) -> float:
    return raw / 1.9 - 127  # SiK's documented conversion, written out independently


async def test_sik_radio_status_gives_link_quality_in_dbm():
    """RADIO_STATUS comes from the radio (system 51, component 68), not from the vehicle: it is
    read, its raw RSSI/noise converted to dBm, and quality is the smaller fade margin / 20 dB."""
    radio = SikRadio(rssi=120, remrssi=130, noise=100, remnoise=90)
    f = await start("ardupilot", radio=radio, cfg={"ack_timeout": 0.6})
    try:
        local = _sik_dbm(120) - _sik_dbm(100)  # 10.5 dB
        remote = _sik_dbm(130) - _sik_dbm(90)  # 21.1 dB
        expected = min(local, remote) / 20.0
        await wait_until(
            lambda: any(
                s.state == LinkState.CONNECTED
                and "SiK" in s.detail
                and s.quality is not None
                and abs(s.quality - expected) < 1e-6
                for s in f.sink.links
            ),
            3.0,
            f"link quality {expected:.3f} from RADIO_STATUS",
        )
        detail = [s.detail for s in f.sink.links if "SiK" in s.detail][-1]
        assert "rssi -64/-59 dBm" in detail and "noise -74/-80 dBm" in detail, detail
        status = f.robot.radio_status
        assert status["rssi_dbm"] == pytest.approx(_sik_dbm(120))
        assert status["remnoise_dbm"] == pytest.approx(_sik_dbm(90))
        assert 0 <= status["txbuf"] <= 100
    finally:
        await stop(f)


async def _follow_circle(robot, seconds: float) -> None:
    t0 = time.monotonic()
    while (t := time.monotonic() - t0) < seconds:
        robot.send_setpoint(Setpoint(t, (0.5 * math.cos(0.6 * t), 0.5 * math.sin(0.6 * t), 1.2)))
        await asyncio.sleep(0.02)


def test_link_plan_counts_real_mavlink2_frames():
    """The budget counts the frames pymavlink actually packs (header, payload, CRC, signature),
    and a serial link's baud bounds the rates."""
    from drivers.mavlink import plan_link

    mav = mav2.MAVLink(None, 255, 190)
    setpoint = mav.set_position_target_local_ned_encode(1, 1, 1, 1, 3576, *[0.5] * 10, 0.1)
    pose = mav.local_position_ned_encode(1, 0.5, 0.5, 0.5, 0.1, 0.1, 0.1)
    att = mav.attitude_encode(1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1)
    up_hz = len(setpoint.pack(mav))
    down_hz = len(pose.pack(mav)) + len(att.pack(mav))
    assert (up_hz, down_hz) == (65, 80)
    free = plan_link(50.0, 2.0, None)
    assert (free.setpoint_hz, free.pose_hz) == (50.0, 50.0)
    assert free.up_bytes_s >= 50 * up_hz and free.down_bytes_s >= 50 * down_hz
    plan = plan_link(50.0, 2.0, 1920.0)  # a 19200-baud serial link: 1920 B/s each way
    assert plan.setpoint_hz < 50 and plan.pose_hz < 50
    assert plan.up_bytes_s <= 0.8 * 1920 and plan.down_bytes_s <= 0.8 * 1920
    assert plan.setpoint_hz * up_hz > 0.7 * 1920 - 100  # not needlessly low
    robot = create_robot({"name": "m", "kind": "mavlink", "uri": "/dev/ttyUSB0:19200"})
    assert robot.link_plan == plan_link(50.0, 2.0, 1920.0, source="serial 19200 baud")


async def test_serial_link_rates_fit_its_baud(caplog):
    """Over a serial port (a pseudo-terminal here) at 19200 baud, 1920 B/s each way: the pose
    (LOCAL_POSITION_NED + ATTITUDE, 80 B a sample) and setpoint (65 B) rates asked for and
    sent fit 80% of it, and the log says the rates were reduced."""
    v = MavlinkVehicle("ardupilot", transport="pty", serial_baud=19200).start()
    room = 0.8 * 1920
    with caplog.at_level("WARNING", logger="drivers.mavlink"):
        async with running(v.uri, v) as robot:
            await wait_until(
                lambda: mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED in v.intervals, 2.0, "pose stream"
            )
            pose_hz = 1 / v.intervals[mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED]
            await robot.takeoff(1.0)
            await _follow_circle(robot, 2.5)
            rate = v.setpoint_rate(2.0)
    assert 5 <= pose_hz and pose_hz * 80 <= room, pose_hz
    assert 0.6 * room <= rate * 65 <= 1.05 * room, rate
    assert any("serial 19200 baud" in rec.message for rec in caplog.records), caplog.text


async def test_rates_fit_a_sik_radio_at_its_default_air_speed(caplog):
    """At 50 Hz, setpoints up and pose plus attitude down need ~7.7 kB/s; a SiK pair at
    AIR_SPEED 64 carries ~3.2 kB/s each way. Once the radio shows itself the rates are cut
    to fit, said in the log: nothing is dropped and nothing waits in the radio's buffer
    longer than its TDM turn."""
    radio = SikRadio()
    with caplog.at_level("WARNING", logger="drivers.mavlink"):
        f = await start("ardupilot", radio=radio, cfg={"ack_timeout": 0.6})
        r, v = f.robot, f.vehicle
        try:
            await r.takeoff(1.0)
            await _follow_circle(r, 4.0)
            rate = v.setpoint_rate(2.0)
            await r.land()
        finally:
            await stop(f)
    summary = radio.summary()
    assert summary["dropped_bytes"] == {"up": 0, "down": 0}, summary
    for direction in ("up", "down"):
        assert summary[f"{direction}_delay_s"]["p95"] < 0.2, summary
    assert 25 <= rate <= 45, rate  # the planned rate arrives at the vehicle
    assert any("rates reduced" in rec.message for rec in caplog.records), caplog.text


async def test_radio_txbuf_throttles_setpoints_when_the_radio_is_slower_than_planned(caplog):
    """The radio runs at AIR_SPEED 32 while the driver plans for SiK's default 64: its txbuf
    falls as our setpoints queue up, and the stream slows until the radio keeps up."""
    radio = SikRadio(32)
    with caplog.at_level("WARNING", logger="drivers.mavlink"):
        f = await start("ardupilot", radio=radio, cfg={"ack_timeout": 1.0, "takeoff_timeout": 10.0})
        r, v = f.robot, f.vehicle
        try:
            await r.takeoff(1.0)
            follow = asyncio.create_task(_follow_circle(r, 12.0))
            await asyncio.sleep(6.0)  # settle
            dropped, delays = radio.dropped["up"], len(radio.delays["up"])
            await follow
            rate = v.setpoint_rate(4.0)
        finally:
            await stop(f)
    assert radio.dropped["up"] == dropped, radio.summary()  # no loss once settled
    late = sorted(radio.delays["up"][delays:])
    assert late[int(0.95 * (len(late) - 1))] < 0.5, radio.summary()
    assert 10 <= rate <= radio.per_direction_bytes_s() / 65, rate
    assert any("radio buffer" in rec.message for rec in caplog.records), caplog.text


@pytest.mark.parametrize("loss", ["commands", "acks"])
async def test_px4_land_holds_under_offboard_until_the_mode_change_is_confirmed(loss):
    """PX4 leaves OFFBOARD for its offboard-loss action COM_OF_LOSS_T (1 s) after the last
    setpoint: the hold streams on until AUTO.LAND is acknowledged or shows in the heartbeat.
    Lost commands are sent again; lost acks are made up for by the heartbeat."""
    f = await start("px4")
    r, v = f.robot, f.vehicle
    try:
        await r.takeoff(1.0)
        if loss == "commands":
            v.lose_commands(mav2.MAV_CMD_DO_SET_MODE, 3)  # every try of one set_mode
        else:
            v.lose_acks(mav2.MAV_CMD_DO_SET_MODE, 100)
        await r.land()
        assert not v.armed and vehicle_enu(v)[2] == 0.0
        assert v.failsafe == "", v.failsafe
        assert (v.lost_commands if loss == "commands" else v.lost_acks) >= 1
    finally:
        await stop(f)
