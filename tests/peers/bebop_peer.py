"""A fake Parrot Bebop 2 on loopback: ARSDK3 discovery over TCP, ARNetworkAL over UDP.

It plays the drone's side of the real protocol (reusing the frame and command codec of
`drivers.arsdk`, which is the published arsdk-xml data; the driver never imports this module):
the JSON handshake, acks of the controller's acknowledged frames and acknowledged events of its
own (FlyingStateChanged and settings states on buffer 126), pings, state events at the Bebop's
~5 Hz, and a vehicle model that responds to PCMD (roll/pitch -> tilt -> acceleration, gaz ->
climb rate, yaw -> yaw rate), with take-off, landing, emergency and battery.

Checked against Parrot's public sources:

* Buffers (Parrot-Developers/libARDiscovery, Sources/Wifi/ARDISCOVERY_DEVICE_Wifi.c,
  `ARDISCOVERY_DEVICE_Wifi_InitBebopNetworkConfiguration`, used for the Bebop 2): the
  controller's emergency buffer (id 12) is DATA_WITH_ACK with a 100 ms ack timeout and an
  infinite number of retries, while the ordinary acknowledged buffer (id 11) gives up after
  3 retries of 500 ms. A controller is expected to repeat Emergency until the drone acks it.
  The peer records the arrival time of every Emergency frame, repeats included
  (`emergency_rx`), so a test can see the controller's retry cadence and that it never gave up.
* Settings (Parrot-Developers/arsdk-xml, xml/ardrone3.xml): PilotingSettings.MaxTilt (1-2-1),
  SpeedSettings.MaxVerticalSpeed (1-11-0) and MaxRotationSpeed (1-11-1) each trigger their one
  *Changed state at once (1-6-1, 1-12-0, 1-12-1: current, min, max), not every setting. PCMD
  roll/pitch are a percentage of the max tilt, gaz of the max vertical speed and yaw of the max
  rotation speed the drone applies. The peer keeps a requested value inside the range it
  reports (`setting_ranges`, a Bebop 2's by default) and echoes what it applied, so a driver
  that scales PCMD by its own request instead of the echo flies with the wrong gain.

Airframe family: `Airframe` holds what differs between real Bebops and conditions (linear drag,
tilt time constant, telemetry rate and extra latency, steady wind, battery sag); `family()`
spans the ranges the position controller must hold across, and `FakeBebop(airframe=...)` /
`VehicleModel.for_airframe` fly one member.

Faults on request: `silent` (neither sends nor hears), `deaf` (sends, hears nothing),
`drop_fraction` (each datagram either way), `send_malformed()` (a burst of broken frames),
`refuse_handshake`, low battery (take-off refused with an AlertStateChanged).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import random
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from drivers import arsdk

log = logging.getLogger(__name__)
G = 9.81
# Bebop 2 ranges (min, max) as its *Changed states report them (MaxTilt in deg, speeds in m/s
# and deg/s); a requested value outside is kept inside.
BEBOP2_RANGES: dict[str, tuple[float, float]] = {
    "MaxAltitude": (0.5, 150.0),
    "MaxDistance": (10.0, 2000.0),
    "MaxTilt": (5.0, 35.0),
    "MaxVerticalSpeed": (0.5, 6.0),
    "MaxRotationSpeed": (10.0, 200.0),
}


@dataclass(frozen=True, slots=True)
class Airframe:
    """One member of the airframe family: what differs between real Bebops and conditions.

    drag: linear drag on the airspeed in 1/s; tilt_tau: time constant from commanded to actual
    tilt in s; telemetry_hz / latency: the odometry event rate and extra delay before an event
    leaves the drone (s); wind: steady wind (east, north) in m/s; sag: fraction of tilt and
    climb authority lost at an empty battery (a sagging battery also slows the tilt response);
    charge: battery fraction at the start, draining by `drain` per second of flight.
    """

    drag: float = 0.6
    tilt_tau: float = 0.12
    telemetry_hz: float = 5.0
    latency: float = 0.0
    wind: tuple[float, float] = (0.0, 0.0)
    sag: float = 0.0
    charge: float = 1.0
    drain: float = 0.0

    def label(self) -> str:
        """A short name for tables."""
        w = math.hypot(*self.wind)
        return (
            f"d{self.drag:.2f} tau{self.tilt_tau:.2f} {self.telemetry_hz:.0f}Hz "
            f"+{self.latency * 1000:.0f}ms w{w:.1f} sag{self.sag:.1f}"
        )


NOMINAL = Airframe()
FAMILY_RANGES = {  # the spread the position controller must hold across (issue: real airframes)
    "drag": (0.3, 0.8),
    "tilt_tau": (0.08, 0.3),
    "telemetry_hz": (5.0, 10.0),
    "latency": (0.0, 0.2),
    "wind": (0.0, 2.0),
}


def family(random_members: int = 36, seed: int = 7) -> list[Airframe]:
    """The nominal airframe, every corner of FAMILY_RANGES with and without a sagging battery
    (wind from a random direction), and `random_members` drawn uniformly inside the ranges."""
    import itertools

    rng = random.Random(seed)
    members = [NOMINAL]

    def wind(speed: float) -> tuple[float, float]:
        a = rng.uniform(-math.pi, math.pi)
        return (speed * math.cos(a), speed * math.sin(a))

    sagging = {"sag": 0.4, "charge": 0.5, "drain": 0.01}  # 80 % authority, falling
    keys = list(FAMILY_RANGES)
    for corner in itertools.product(*(FAMILY_RANGES[k] for k in keys)):
        values = dict(zip(keys, corner, strict=True))
        for battery in ({}, sagging):
            members.append(Airframe(**{**values, "wind": wind(values["wind"]), **battery}))
    for _ in range(random_members):
        values = {k: rng.uniform(*FAMILY_RANGES[k]) for k in keys}
        battery = sagging if rng.random() < 0.5 else {}
        members.append(Airframe(**{**values, "wind": wind(values["wind"]), **battery}))
    return members


@dataclass
class VehicleModel:
    """Point-mass quadrotor in ENU with first-order attitude and climb-rate response."""

    position: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    velocity: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    yaw: float = 0.0  # ENU, counter-clockwise from east
    roll: float = 0.0  # rad, positive = right wing down
    pitch: float = 0.0  # rad, positive = nose down (forward)
    state: str = "landed"
    state_since: float = 0.0
    max_tilt: float = math.radians(15.0)
    max_vertical_speed: float = 1.0
    max_rotation_speed: float = math.radians(100.0)
    max_altitude: float = 3.0
    max_distance: float = 10.0
    no_fly_over: bool = True
    takeoff_height: float = 1.0
    drag: float = 0.6  # 1/s, on the airspeed
    tilt_tau: float = 0.12
    climb_tau: float = 0.2
    wind: tuple[float, float] = (0.0, 0.0)  # steady wind (east, north), m/s
    sag: float = 0.0  # tilt/climb authority lost at an empty battery
    charge: float = 1.0  # battery fraction
    move_goal: list[float] | None = None
    move_done: bool = False

    @classmethod
    def for_airframe(cls, airframe: Airframe, **kw: object) -> VehicleModel:
        """A vehicle with the dynamics of one family member."""
        return cls(
            drag=airframe.drag,
            tilt_tau=airframe.tilt_tau,
            wind=airframe.wind,
            sag=airframe.sag,
            charge=airframe.charge,
            **kw,  # type: ignore[arg-type]
        )

    @property
    def authority(self) -> float:
        """Fraction of the commanded tilt and climb the sagging battery still delivers."""
        return 1.0 - self.sag * (1.0 - max(0.0, min(1.0, self.charge)))

    def set_state(self, state: str, t: float) -> None:
        """Change the flying state (the peer announces it)."""
        self.state = state
        self.state_since = t

    def step(self, t: float, dt: float, pcmd: dict | None) -> None:
        """Advance by dt under the latest PCMD (None = none fresh: hover and brake)."""
        p, v = self.position, self.velocity
        roll_cmd = pitch_cmd = 0.0
        vz_cmd = 0.0
        yaw_rate = 0.0
        if self.state in ("hovering", "flying"):
            if pcmd is not None:
                vz_cmd = pcmd["gaz"] / 100.0 * self.max_vertical_speed
                yaw_rate = -pcmd["yaw"] / 100.0 * self.max_rotation_speed
            if pcmd is not None and pcmd["flag"]:
                roll_cmd = pcmd["roll"] / 100.0 * self.max_tilt
                pitch_cmd = pcmd["pitch"] / 100.0 * self.max_tilt
            elif self.move_goal is not None:
                self._steer_to_goal()
                return self._integrate(dt, 0.0, 0.0, 0.0, 0.0, kinematic=True)
            else:
                roll_cmd, pitch_cmd = self._own_hover()
            if self.state == "hovering" and (
                pcmd is not None and any(pcmd[k] for k in ("roll", "pitch", "gaz", "yaw"))
            ):
                self.set_state("flying", t)
            elif (
                self.state == "flying"
                and math.hypot(*v) < 0.05
                and (pcmd is None or not pcmd["flag"])
            ):
                self.set_state("hovering", t)
        elif self.state == "takingoff":
            roll_cmd, pitch_cmd = self._own_hover()
            vz_cmd = 1.0 if p[2] < self.takeoff_height else 0.0
            if p[2] >= self.takeoff_height - 0.02:
                self.set_state("hovering", t)
        elif self.state == "landing":
            roll_cmd, pitch_cmd = self._own_hover()
            vz_cmd = -0.7
            if p[2] <= 0.01:
                self.position[2] = 0.0
                self.velocity[:] = [0.0, 0.0, 0.0]
                self.set_state("landed", t)
        elif self.state == "emergency":
            self.position[2] = 0.0
            self.velocity[:] = [0.0, 0.0, 0.0]
            self.roll = self.pitch = 0.0
            if t - self.state_since > 0.5:
                self.set_state("landed", t)
            return None
        if self.state == "landed":
            self.velocity[:] = [0.0, 0.0, 0.0]
            self.roll = self.pitch = 0.0
            return None
        self._integrate(dt, roll_cmd, pitch_cmd, vz_cmd, yaw_rate)
        return None

    def _own_hover(self) -> tuple[float, float]:
        """The Bebop's own hold (PCMD flag 0, take-off, landing): brake the ground speed and
        lean into the wind, as its optical-flow loop does; returns (roll, pitch) commands."""
        v = self.velocity
        ax = -1.5 * v[0] + self.drag * (v[0] - self.wind[0])
        ay = -1.5 * v[1] + self.drag * (v[1] - self.wind[1])
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        fwd, right = c * ax + s * ay, s * ax - c * ay
        lim = self.max_tilt
        return (
            max(-lim, min(lim, math.atan(right / G))),
            max(-lim, min(lim, math.atan(fwd / G))),
        )

    def _steer_to_goal(self) -> None:
        goal = self.move_goal
        assert goal is not None
        d = [goal[i] - self.position[i] for i in range(3)]
        dist = math.sqrt(sum(x * x for x in d))
        if dist < 0.05:
            self.velocity[:] = [0.0, 0.0, 0.0]
            self.move_goal = None
            self.move_done = True
            return
        speed = min(0.8, dist * 1.5)
        self.velocity[:] = [x / dist * speed for x in d]

    def _integrate(
        self,
        dt: float,
        roll_cmd: float,
        pitch_cmd: float,
        vz_cmd: float,
        yaw_rate: float,
        kinematic: bool = False,
    ) -> None:
        p, v = self.position, self.velocity
        if not kinematic:
            auth = self.authority
            k = min(1.0, dt * auth / self.tilt_tau)
            self.roll += (auth * roll_cmd - self.roll) * k
            self.pitch += (auth * pitch_cmd - self.pitch) * k
            a_fwd, a_right = G * math.tan(self.pitch), G * math.tan(self.roll)
            c, s = math.cos(self.yaw), math.sin(self.yaw)
            ax = c * a_fwd + s * a_right - self.drag * (v[0] - self.wind[0])
            ay = s * a_fwd - c * a_right - self.drag * (v[1] - self.wind[1])
            v[0] += ax * dt
            v[1] += ay * dt
            v[2] += (auth * vz_cmd - v[2]) * min(1.0, dt / self.climb_tau)
            self.yaw = math.atan2(
                math.sin(self.yaw + yaw_rate * dt), math.cos(self.yaw + yaw_rate * dt)
            )
        for i in range(3):
            p[i] += v[i] * dt
        if p[2] > self.max_altitude:
            p[2], v[2] = self.max_altitude, min(0.0, v[2])
        if p[2] < 0.0:
            p[2], v[2] = 0.0, max(0.0, v[2])
        dist = math.hypot(p[0], p[1])
        if self.no_fly_over and dist > self.max_distance:
            p[0], p[1] = p[0] * self.max_distance / dist, p[1] * self.max_distance / dist
            v[0] = v[1] = 0.0


class _PeerLink(arsdk.ArsdkLink):
    """The drone's end of the link, with the fault hooks."""

    def __init__(self, peer: FakeBebop) -> None:
        super().__init__(peer._on_command, ack_timeout=0.15, retries=5)
        self.peer = peer

    def transmit(self, data: bytes) -> None:
        if self.peer.silent or self.peer._rng.random() < self.peer.drop_fraction:
            return
        super().transmit(data)

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        if self.peer.silent or self.peer.deaf or self.peer._rng.random() < self.peer.drop_fraction:
            return
        super().datagram_received(data, addr)

    def _handle_frame(self, frame: arsdk.Frame, now: float) -> None:
        if frame.type == arsdk.FRAME_DATA_WITH_ACK and frame.buffer == arsdk.BUF_C2D_EMERGENCY:
            self.peer.emergency_rx.append(now)  # every copy, repeats included
        super()._handle_frame(frame, now)


class FakeBebop:
    """The fake drone: `await start()`, point the driver at `discovery_port`, `await stop()`."""

    def __init__(
        self,
        *,
        state_hz: float = 5.0,
        battery: int = 80,
        sim_hz: float = 50.0,
        seed: int = 1,
        discovery_port: int = 0,
        airframe: Airframe | None = None,
        setting_ranges: dict[str, tuple[float, float]] | None = None,
    ) -> None:
        self.airframe = airframe
        self.state_hz = state_hz if airframe is None else airframe.telemetry_hz
        self.latency = 0.0 if airframe is None else airframe.latency
        self.sim_hz = sim_hz
        self.battery = battery
        self.vehicle = VehicleModel() if airframe is None else VehicleModel.for_airframe(airframe)
        self.setting_ranges = {**BEBOP2_RANGES, **(setting_ranges or {})}
        self.emergency_rx: list[float] = []
        self.alert = "none"
        self.silent = False
        self.drop_fraction = 0.0
        self.refuse_handshake = False
        self.deaf = False
        self.history: list[tuple[float, tuple[float, float, float]]] = []
        self.handshakes: list[dict] = []
        self.pcmd_log: list[tuple[float, dict]] = []
        self.received: dict[str, int] = {}
        self.settings: dict[str, float] = {}
        self.discovery_port = discovery_port
        self.c2d_port = 0
        self._rng = random.Random(seed)
        self._link: _PeerLink | None = None
        self._server: asyncio.Server | None = None
        self._tasks: list[asyncio.Task] = []
        self._pcmd: dict | None = None
        self._pcmd_t = -1.0
        self._battery_sent = -1

    # lifecycle ---------------------------------------------------------------------------------
    async def start(self) -> None:
        """Open the TCP discovery server and the UDP command port on 127.0.0.1 (free ports)."""
        loop = asyncio.get_running_loop()
        link = _PeerLink(self)
        await loop.create_datagram_endpoint(lambda: link, local_addr=("127.0.0.1", 0))
        self._link = link
        assert link.transport is not None
        self.c2d_port = link.transport.get_extra_info("sockname")[1]
        self._server = await asyncio.start_server(self._handshake, "127.0.0.1", self.discovery_port)
        self.discovery_port = self._server.sockets[0].getsockname()[1]
        self._tasks = [
            asyncio.create_task(self._sim_loop()),
            asyncio.create_task(self._ping_loop()),
        ]

    async def stop(self) -> None:
        """Close everything."""
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
        if self._link is not None:
            self._link.close()

    @property
    def link_stats(self) -> arsdk.LinkStats:
        """The peer side's link counters."""
        assert self._link is not None
        return self._link.stats

    async def _handshake(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            raw = await asyncio.wait_for(reader.readuntil(b"\x00"), 2.0)
            request = json.loads(raw.rstrip(b"\x00"))
            self.handshakes.append(request)
            if self.refuse_handshake:
                reply = {"status": -1}
            else:
                assert self._link is not None
                host = writer.get_extra_info("peername")[0]
                self._link.remote = (host, int(request["d2c_port"]))
                self._link._last_acked_rx.clear()
                reply = {
                    "status": 0,
                    "c2d_port": self.c2d_port,
                    "arstream_fragment_size": 65000,
                    "arstream_fragment_maximum_number": 4,
                    "arstream_max_ack_interval": 0,
                    "c2d_update_port": 51,
                    "c2d_user_port": 21,
                }
            writer.write(json.dumps(reply).encode() + b"\x00")
            await writer.drain()
        except (asyncio.IncompleteReadError, TimeoutError, json.JSONDecodeError, KeyError) as exc:
            log.debug("handshake failed: %s", exc)
        finally:
            writer.close()

    # outgoing events ---------------------------------------------------------------------------
    def _send(self, name: str, acked: bool = False, **args: object) -> None:
        link = self._link
        if link is None or link.remote is None:
            return
        payload = arsdk.encode_command(name, **args)
        if acked:
            task = asyncio.get_running_loop().create_task(self._send_acked(link, payload))
            self._tasks.append(task)
            task.add_done_callback(lambda t: self._tasks.remove(t) if t in self._tasks else None)
        else:
            link.send_nonack(arsdk.BUF_D2C_NONACK, payload)

    async def _send_acked(self, link: arsdk.ArsdkLink, payload: bytes) -> None:
        with contextlib.suppress(Exception):
            await link.send_ack(arsdk.BUF_D2C_ACK, payload)

    def _send_flying_state(self) -> None:
        self._send(
            "PilotingState.FlyingStateChanged",
            acked=True,
            state=arsdk.FLYING_STATES.index(self.vehicle.state),
        )

    def _send_alert(self) -> None:
        self._send(
            "PilotingState.AlertStateChanged",
            acked=True,
            state=arsdk.ALERT_STATES.index(self.alert),
        )

    def _send_telemetry(self, delayed: bool = True) -> None:
        """The odometry events, sampled now and sent after the airframe's extra latency."""
        m = self.vehicle
        v = m.velocity
        yaw_ned = math.atan2(math.sin(math.pi / 2 - m.yaw), math.cos(math.pi / 2 - m.yaw))
        events = (
            ("PilotingState.SpeedChanged", {"speedX": v[1], "speedY": v[0], "speedZ": -v[2]}),
            ("PilotingState.AttitudeChanged", {"roll": m.roll, "pitch": -m.pitch, "yaw": yaw_ned}),
            ("PilotingState.AltitudeChanged", {"altitude": m.position[2]}),
            (
                "PilotingState.PositionChanged",
                {"latitude": 500.0, "longitude": 500.0, "altitude": 500.0},
            ),
        )

        def send() -> None:
            if not self.silent:
                for name, args in events:
                    self._send(name, **args)

        if delayed and self.latency > 0:
            asyncio.get_running_loop().call_later(self.latency, send)
        else:
            send()

    def _send_battery(self) -> None:
        self._battery_sent = self.battery
        self._send("CommonState.BatteryStateChanged", percent=self.battery)

    _SETTING_STATES = {  # setting -> its *Changed state (arsdk-xml ardrone3.xml)
        "MaxAltitude": "PilotingSettingsState.MaxAltitudeChanged",
        "MaxDistance": "PilotingSettingsState.MaxDistanceChanged",
        "MaxTilt": "PilotingSettingsState.MaxTiltChanged",
        "MaxVerticalSpeed": "SpeedSettingsState.MaxVerticalSpeedChanged",
        "MaxRotationSpeed": "SpeedSettingsState.MaxRotationSpeedChanged",
        "NoFlyOverMaxDistance": "PilotingSettingsState.NoFlyOverMaxDistanceChanged",
        "ReturnHomeDelay": "GPSSettingsState.ReturnHomeDelayChanged",
    }

    def _setting_value(self, setting: str) -> float:
        m = self.vehicle
        return {
            "MaxAltitude": m.max_altitude,
            "MaxDistance": m.max_distance,
            "MaxTilt": math.degrees(m.max_tilt),
            "MaxVerticalSpeed": m.max_vertical_speed,
            "MaxRotationSpeed": math.degrees(m.max_rotation_speed),
            "NoFlyOverMaxDistance": int(m.no_fly_over),
            "ReturnHomeDelay": int(self.settings.get("ReturnHomeDelay", 60)),
        }[setting]

    def _send_setting(self, setting: str) -> None:
        """Echo one setting as its *Changed state: current (what is applied), min, max."""
        name = self._SETTING_STATES[setting]
        value = self._setting_value(setting)
        if setting in self.setting_ranges:
            lo, hi = self.setting_ranges[setting]
            self._send(name, acked=True, current=value, min=lo, max=hi)
        elif setting == "NoFlyOverMaxDistance":
            self._send(name, acked=True, shouldNotFlyOver=int(value))
        else:
            self._send(name, acked=True, delay=int(value))

    def _send_settings(self) -> None:
        for setting in self._SETTING_STATES:
            self._send_setting(setting)

    def send_malformed(self) -> int:
        """Send a burst of broken datagrams; returns how many the driver should count as malformed."""
        link = self._link
        assert link is not None and link.transport is not None and link.remote is not None
        good = arsdk.encode_command(
            "PilotingState.SpeedChanged", speedX=0.0, speedY=0.0, speedZ=0.0
        )
        bad = [
            b"\x02\x7f",  # truncated header
            bytes([9, 127, 0, 11, 0, 0, 0, 1, 2, 3, 4]),  # unknown frame type
            bytes([2, 127, 0, 200, 0, 0, 0]) + good,  # size larger than the datagram
            bytes([2, 127, 0, 3, 0, 0, 0]),  # size smaller than the header
            arsdk.encode_frame(
                arsdk.Frame(arsdk.FRAME_DATA, 127, 7, good[:-3])
            ),  # truncated command
            arsdk.encode_frame(arsdk.Frame(arsdk.FRAME_DATA, 127, 8, b"\x01")),  # no command header
        ]
        for data in bad:
            link.transport.sendto(data, link.remote)
        return len(bad)

    def power_off(self) -> None:
        """Press the power button: announce NetworkEvent.Disconnection (off_button), go silent."""
        self._send("NetworkEvent.Disconnection", cause=0)
        self.silent = True

    def send_unknown(self, count: int = 3) -> None:
        """Send well-formed commands the driver does not know (counted as unknown, ignored)."""
        link = self._link
        assert link is not None
        for i in range(count):
            link.send_nonack(arsdk.BUF_D2C_NONACK, bytes([1, 99, i, 0, 42]))

    # incoming commands -------------------------------------------------------------------------
    def _on_command(self, cmd: arsdk.Command, buffer: int, t: float) -> None:
        self.received[cmd.name] = self.received.get(cmd.name, 0) + 1
        m = self.vehicle
        a = cmd.args
        name = cmd.name
        if name == "Piloting.PCMD":
            self._pcmd, self._pcmd_t = a, t
            self.pcmd_log.append((t, a))
        elif name == "Piloting.TakeOff":
            if self.battery < 10:
                self.alert = "critical_battery"
                self._send_alert()
            elif m.state == "landed":
                m.set_state("takingoff", t)
        elif name == "Piloting.Landing":
            if m.state in ("takingoff", "hovering", "flying"):
                m.move_goal = None
                m.set_state("landing", t)
        elif name == "Piloting.Emergency":
            if m.state != "landed":
                m.set_state("emergency", t)
        elif name == "Piloting.moveBy":
            c, s = math.cos(m.yaw), math.sin(m.yaw)
            dx, dy = c * a["dX"] + s * a["dY"], s * a["dX"] - c * a["dY"]
            m.move_goal = [m.position[0] + dx, m.position[1] + dy, m.position[2] - a["dZ"]]
        elif name.startswith(("PilotingSettings.", "SpeedSettings.", "GPSSettings.")):
            self._apply_setting(name.split(".")[1], next(iter(a.values())))
        elif name == "Common.AllStates":
            self._send_flying_state()
            self._send_alert()
            self._send_battery()
            self._send_telemetry()
            self._send("CommonState.AllStatesChanged", acked=True)
        elif name == "Settings.AllSettings":
            self._send_settings()
            self._send("SettingsState.AllSettingsChanged", acked=True)

    def _apply_setting(self, setting: str, value: float) -> None:
        m = self.vehicle
        self.settings[setting] = value
        if setting in self.setting_ranges:  # kept inside the range the drone reports
            lo, hi = self.setting_ranges[setting]
            value = max(lo, min(hi, value))
        if setting == "MaxAltitude":
            m.max_altitude = value
        elif setting == "MaxDistance":
            m.max_distance = value
        elif setting == "NoFlyOverMaxDistance":
            m.no_fly_over = bool(value)
        elif setting == "MaxTilt":
            m.max_tilt = math.radians(value)
        elif setting == "MaxVerticalSpeed":
            m.max_vertical_speed = value
        elif setting == "MaxRotationSpeed":
            m.max_rotation_speed = math.radians(value)
        if setting in self._SETTING_STATES:
            self._send_setting(setting)

    # loops -------------------------------------------------------------------------------------
    async def _sim_loop(self) -> None:
        dt = 1.0 / self.sim_hz
        next_state = 0.0
        next_battery = 0.0
        last_state = self.vehicle.state
        flight_time = 0.0
        t = time.monotonic()
        while True:
            await asyncio.sleep(dt)
            now = time.monotonic()
            step, t = min(now - t, 0.2), now
            fresh = self._pcmd if now - self._pcmd_t < 0.5 else None
            self.vehicle.step(now, step, fresh)
            self.history.append(
                (
                    now,
                    (self.vehicle.position[0], self.vehicle.position[1], self.vehicle.position[2]),
                )
            )
            if self.vehicle.move_done:
                self.vehicle.move_done = False
                self._send(
                    "PilotingEvent.moveByEnd", acked=True, dX=0.0, dY=0.0, dZ=0.0, dPsi=0.0, error=0
                )
            if self.vehicle.state != last_state:
                last_state = self.vehicle.state
                self._send_flying_state()
            if self.vehicle.state in ("hovering", "flying"):
                flight_time += step
                if flight_time > 20.0 and self.battery > 0:
                    flight_time = 0.0
                    self.battery -= 1
                if self.airframe is not None:  # a family member's battery sags as it flies
                    self.vehicle.charge = max(0.0, self.vehicle.charge - self.airframe.drain * step)
            if self.silent:
                continue
            if now >= next_state:
                next_state = max(next_state + 1.0 / self.state_hz, now - 0.5 / self.state_hz)
                self._send_telemetry()
            if now >= next_battery or self.battery != self._battery_sent:
                next_battery = now + 1.0
                self._send_battery()

    async def _ping_loop(self) -> None:
        while True:
            await asyncio.sleep(0.5)
            if self._link is not None and self._link.remote is not None:
                self._link.send_ping()


def parse_airframe(text: str) -> Airframe:
    """`drag,tilt_tau,telemetry_hz,latency[,wind_east,wind_north[,sag]]` -> Airframe (a sagging
    battery starts at half charge and drains 1 %/s of flight)."""
    values = [float(v) for v in text.split(",")]
    if not 4 <= len(values) <= 7 or len(values) == 5:
        raise ValueError(f"airframe {text!r}: drag,tilt_tau,telemetry_hz,latency[,wx,wy[,sag]]")
    wind = (values[4], values[5]) if len(values) >= 6 else (0.0, 0.0)
    sag = values[6] if len(values) == 7 else 0.0
    battery = {"sag": sag, "charge": 0.5, "drain": 0.01} if sag > 0 else {}
    return Airframe(values[0], values[1], values[2], values[3], wind, **battery)


async def _serve(port: int, as_json: bool, airframe: Airframe | None = None) -> None:
    import signal

    peer = FakeBebop(discovery_port=port, airframe=airframe)
    await peer.start()
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    if as_json:
        print(json.dumps({"port": peer.discovery_port, "c2d_port": peer.c2d_port}), flush=True)
    log.info(
        "fake Bebop 2: discovery on 127.0.0.1:%d, c2d UDP %d", peer.discovery_port, peer.c2d_port
    )
    try:
        await stop.wait()
    finally:
        await peer.stop()
    if as_json:  # what was delivered, for benchmarks: PCMDs while flying and their rate
        times = [t for t, a in peer.pcmd_log]
        flying = [t for t, a in peer.pcmd_log if a["flag"]]
        span = flying[-1] - flying[0] if len(flying) > 1 else math.nan
        rate = (len(flying) - 1) / span if len(flying) > 1 else 0.0
        summary = {
            "pcmds": len(times),
            "pcmds_flag": len(flying),
            "rate_hz": rate,
            "state": peer.vehicle.state,
            "max_height": max((p[2] for _, p in peer.history), default=0.0),
            "received": peer.received,
        }
        print(json.dumps(summary), flush=True)


@contextlib.contextmanager
def peer_process(timeout: float = 15.0, airframe: str = "") -> Iterator[tuple[int, dict]]:
    """Run the fake drone in its own process on a free port (`--port 0 --json`), optionally
    flying an `--airframe` (see `parse_airframe`).

    Yields (discovery port, summary); after the block the process is stopped and `summary` is
    filled with what it reports on exit (PCMDs delivered, rate, state, max height, received)."""
    repo = Path(__file__).resolve().parents[2]
    extra = ["--airframe", airframe] if airframe else []
    proc = subprocess.Popen(
        [sys.executable, "-m", "tests.peers.bebop_peer", "--port", "0", "--json", *extra],
        cwd=repo,
        stdout=subprocess.PIPE,
        text=True,
    )
    summary: dict = {}
    try:
        assert proc.stdout is not None
        yield json.loads(proc.stdout.readline())["port"], summary
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=timeout)
    summary.update(json.loads(out.strip().splitlines()[-1]))


def main() -> None:
    """`python -m tests.peers.bebop_peer --port 44444`: run the fake drone until interrupted."""
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--port", type=int, default=arsdk.DISCOVERY_PORT, help="TCP discovery port (0 = any)"
    )
    parser.add_argument(
        "--json", action="store_true", help="print the port, and on exit what was delivered"
    )
    parser.add_argument(
        "--airframe",
        type=parse_airframe,
        default=None,
        help="fly a family member: drag,tilt_tau,telemetry_hz,latency[,wind_e,wind_n[,sag]]",
    )
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO)
    asyncio.run(_serve(args.port, args.json, args.airframe))


if __name__ == "__main__":
    main()
