"""The fleet: several daemons share their robots over Zenoh; each robot has one owner at a time.

A daemon with a `[fleet]` table joins the fleet through a Zenoh router (or peers) and

* serves each of its own robots (`FleetServer`): it publishes the robot's state and answers a
  command/lease queryable; it is the robot's safety authority: every remote setpoint passes its
  `FleetGate` (geofence, keep-out around every person it knows of, speed), a watchdog holds the
  robot when the holder's setpoints stop and then applies the daemon's `on_link_loss` policy;
* uses robots of other daemons as local ones (`RemoteRobot`, `kind = "remote"`,
  `uri = "<node>/<robot>"`, or every robot of the fleet with `discover = true`): the engine
  cannot tell them apart from a driver.

Keys (`pointd/<node>/fleet/...`, node = the robot's daemon):
  robots/<robot>/state      JSON, `state_hz`: pose, flight, link, battery, mode, owner, epoch
  robots/<robot>/setpoint   put by the lease holder: {"lease", "seq", "p", "people", "t"} (t: the
                            sender's monotonic stamp of the sample it came from; informational)
  robots/<robot>/ctl/<verb> queryable: acquire, release, takeover, takeoff, land, hover, jump,
                            led, estop; payload JSON, reply {"ok": true, ...} or an error reply
  node                      1 Hz: the daemon's users (and what they fly), robots, remote robots
  events                    lease events: granted, released, revoked, taken_over, hold
  alive                     liveliness token of the daemon's fleet session
  robots/<robot>/alive      liveliness token per served robot: what `discover = true` finds

Leases: a robot's daemon answers every ctl query for that robot on its one event loop, so
lease decisions are serial and there is at most one holder; the reply carries a random token
that only the holder knows (the reply travels over mTLS), and a setpoint is applied only with
the current token. A holder whose liveliness token disappears (process killed, partition,
router down) or whose setpoints stop for `hold_after_s` loses the lease and the robot holds;
it must engage again. A restarted robot daemon starts with no leases and a new `epoch`, so a
holder sees at once that its lease is gone. Why this cannot give a robot to two users:
docs/fleet.md.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import secrets
import threading
import time
from collections import deque
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import zenoh

from pointd.core.actions import Hover, Jump, RobotLed
from pointd.core.engine import CommandError
from pointd.core.fleetgate import IDENTITY, FleetGate, GateLimits, person_in_r
from pointd.core.interaction import SELECTABLE, Effects, RobotMode
from pointd.core.settings import RobotSpec
from pointd.core.types import (
    Battery,
    FlightState,
    Led,
    LedMode,
    LinkState,
    LinkStatus,
    Pose,
    Setpoint,
)
from pointd.runtime.devices import DeviceError, DeviceTimeout, Robot, RobotSink
from pointd.runtime.security import tls_section
from pointd.runtime.wire import (
    MAX_FLEET_MESSAGE_BYTES,
    MAX_STATE_DEPTH,
    PayloadError,
    dumps,
    limit_intake,
    loads_object,
    zenoh_config,
)

log = logging.getLogger(__name__)

FLEET_KEYS = {
    "connect", "listen", "mode", "state_hz", "hold_after_s", "operators", "role",
    "tls_ca", "tls_cert", "tls_key", "query_timeout_s", "discover",
}  # fmt: skip
ROLES = ("daemon", "operator")
VERBS = ("acquire", "release", "takeover", "takeoff", "land", "hover", "jump", "led", "estop")
STALE_STATE_S = 0.5
"""A remote robot whose state is older than this is reported stale to its engine."""
PEOPLE_TTL_S = 1.0


class FleetJoinError(RuntimeError):
    """The fleet session could not be opened (router unreachable, certificate refused)."""


def fleet_key(node: str, *parts: str) -> str:
    """`pointd/<node>/fleet/<parts...>`."""
    return "/".join(("pointd", node, "fleet", *parts))


@dataclass(frozen=True)
class FleetConfig:
    """The `[fleet]` table, validated."""

    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    mode: str = "client"
    state_hz: float = 25.0
    hold_after_s: float = 0.3
    operators: tuple[str, ...] = ()
    role: str = "daemon"
    tls_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None
    query_timeout_s: float = 1.0
    discover: bool = False

    @classmethod
    def from_table(cls, table: Mapping[str, Any]) -> FleetConfig:
        """Validate; ValueError starts with the key it is about."""
        unknown = sorted(set(table) - FLEET_KEYS)
        if unknown:
            raise ValueError(f"{unknown[0]}: unknown key (allowed: {', '.join(sorted(FLEET_KEYS))})")
        out: dict[str, Any] = {}
        for k in ("connect", "listen", "operators"):
            v = table.get(k, [])
            if not isinstance(v, list | tuple) or not all(isinstance(s, str) and s for s in v):
                raise ValueError(f"{k}: must be a list of strings")
            out[k] = tuple(v)
        mode = table.get("mode", "client")
        if mode not in ("client", "peer"):
            raise ValueError(f"mode: must be 'client' or 'peer', got {mode!r}")
        if not out["connect"] and not out["listen"]:
            raise ValueError("connect: the fleet router's endpoint is needed (e.g. ['tls/10.0.0.1:7447'])")
        for k, lo, hi in (("state_hz", 1.0, 200.0), ("hold_after_s", 0.05, 0.45), ("query_timeout_s", 0.1, 10.0)):
            v = table.get(k, getattr(cls, k))
            if not isinstance(v, int | float) or isinstance(v, bool) or not lo <= v <= hi:
                raise ValueError(f"{k}: must be a number in [{lo}, {hi}], got {v!r}")
            out[k] = float(v)
        discover = table.get("discover", False)
        if not isinstance(discover, bool):
            raise ValueError(f"discover: must be true or false, got {discover!r}")
        role = table.get("role", "daemon")
        if role not in ROLES:
            raise ValueError(f"role: must be one of {', '.join(ROLES)}, got {role!r}")
        tls = {k: table.get(k) for k in ("tls_ca", "tls_cert", "tls_key")}
        for k, v in tls.items():
            if v is not None and (not isinstance(v, str) or not v):
                raise ValueError(f"{k}: must be a file path")
        if (tls["tls_cert"] is None) != (tls["tls_key"] is None):
            raise ValueError("tls_cert: a certificate needs its key (tls_key) and the key its certificate")
        return cls(mode=mode, role=role, discover=discover, **out, **tls)

    def zenoh(self) -> zenoh.Config:
        """The fleet session's Zenoh config: endpoints, scouting off, mTLS when configured, and
        nothing reassembled past MAX_FLEET_MESSAGE_BYTES (`limit_intake`)."""
        cfg = limit_intake(
            zenoh_config(self.mode, listen=self.listen, connect=self.connect),
            MAX_FLEET_MESSAGE_BYTES,
        )
        if self.tls_ca is not None or self.tls_cert is not None:
            tls = tls_section(self.tls_ca, self.tls_cert, self.tls_key, mtls=True, listen=bool(self.listen))
            cfg.insert_json5("transport/link/tls", json.dumps(tls))
        return cfg


def parse_fleet(raw: Mapping[str, Any] | None) -> FleetConfig | None:
    """The `[fleet]` table of a config's raw TOML, or None when the daemon is not in a fleet."""
    if not raw or raw.get("fleet") is None:
        return None
    table = raw["fleet"]
    if not isinstance(table, Mapping):
        raise ValueError("fleet: must be a table")
    try:
        return FleetConfig.from_table(table)
    except ValueError as exc:
        raise ValueError(f"fleet.{exc}") from None


def _loads(payload: Any) -> dict:
    try:
        msg = json.loads(payload.to_bytes() if payload is not None else b"{}")
    except (ValueError, RecursionError):
        return {}
    return msg if isinstance(msg, dict) else {}


# -- the robot's side ---------------------------------------------------------------------


@dataclass
class Lease:
    """Who may steer one robot now; `token` is known only to the server and the holder."""

    node: str
    user: str
    token: str
    since: float
    last_sp: float | None = None
    seq: int = -1

    @property
    def holder(self) -> str:
        return f"{self.node}/{self.user}"


class _TeeSink:
    """Passes a robot's telemetry to the engine and keeps the latest for the fleet."""

    def __init__(self, inner: RobotSink, wrap: LeasedRobot) -> None:
        self._inner, self._wrap = inner, wrap

    def on_pose(self, pose: Pose) -> None:
        self._wrap.pose = pose
        self._inner.on_pose(pose)

    def on_flight_state(self, state: FlightState) -> None:
        self._wrap.flight = state
        self._inner.on_flight_state(state)

    def on_link(self, status: LinkStatus) -> None:
        self._wrap.link = status
        self._inner.on_link(status)

    def on_battery(self, battery: Battery) -> None:
        self._wrap.battery = battery
        self._inner.on_battery(battery)


class LeasedRobot:
    """A local robot in a fleet: the only way to its device, so a lease is enforced here.

    While a remote holder has the lease, the local engine's setpoints are dropped (the engine
    may still hover, land or stop it: those keep it safe); `direct()` is the remote path."""

    def __init__(self, inner: Robot) -> None:
        self.inner = inner
        self.name = inner.name
        self.remote_lease = False
        self.pose: Pose | None = None
        self.flight = FlightState.UNKNOWN
        self.link: LinkStatus | None = None
        self.battery: Battery | None = None
        self.dropped_local = 0

    async def run(self, sink: RobotSink) -> None:
        await self.inner.run(_TeeSink(sink, self))

    def send_setpoint(self, setpoint: Setpoint) -> None:
        if self.remote_lease:
            self.dropped_local += 1
            return
        self.inner.send_setpoint(setpoint)

    def direct(self, setpoint: Setpoint) -> None:
        """A remote holder's setpoint, already through the gate."""
        self.inner.send_setpoint(setpoint)

    async def takeoff(self, height: float) -> None:
        await self.inner.takeoff(height)

    async def land(self) -> None:
        await self.inner.land()

    async def hover(self) -> None:
        await self.inner.hover()

    async def jump(self) -> None:
        await self.inner.jump()

    async def set_led(self, led: Led) -> None:
        await self.inner.set_led(led)

    async def emergency_stop(self) -> None:
        await self.inner.emergency_stop()

    def __getattr__(self, name: str) -> Any:  # send_external_pose and driver extras
        return getattr(self.inner, name)


class FleetServer:
    """Serves this daemon's robots to the fleet and is their safety authority."""

    def __init__(self, node: FleetNode, sup: Any, robots: dict[str, LeasedRobot]) -> None:
        self.fleet = node
        self.sup = sup
        self.robots = robots
        self.leases: dict[str, Lease] = {}
        safety = sup.config.engine.safety
        limits = GateLimits(
            tuple(safety.geofence_min), tuple(safety.geofence_max), safety.keep_out_radius, safety.max_speed
        )
        specs = {r.name: r for r in sup.config.engine.robots}
        self.gates = {n: FleetGate(limits, specs[n].frame or IDENTITY) for n in robots}
        self.people: dict[str, dict[str, tuple[float, tuple[float, float, float]]]] = {n: {} for n in robots}
        self.accepted = 0
        self.rejected = 0
        self.holds = 0
        self.last_hold: dict[str, float] = {}
        self._seq: dict[str, int] = {}
        self._due: dict[str, float] = {}
        self._last_summary = -math.inf

    # -- Zenoh side (threads) -> loop

    def declare(self, s: zenoh.Session) -> list[Any]:
        n = self.fleet.node
        out = []
        for name in self.robots:
            out.append(s.declare_subscriber(fleet_key(n, "robots", name, "setpoint"), lambda smp, r=name: self.fleet.post(self._on_setpoint, r, smp.payload.to_bytes())))
            out.append(s.declare_subscriber(fleet_key(n, "robots", name, "people", "**"), lambda smp, r=name: self.fleet.post(self._on_people, r, str(smp.key_expr), smp.payload.to_bytes())))
            out.append(s.declare_queryable(fleet_key(n, "robots", name, "ctl", "*"), lambda q, r=name: self.fleet.answer(q, self._ctl, r)))
        return out

    # -- on the loop

    def _engine_robot(self, name: str) -> Any:
        return self.sup.engine.core.robots[name]

    def _people_r(self, name: str, now: float, extra: Sequence[Sequence[float]] = ()) -> list[Sequence[float]]:
        track = self._engine_robot(name)
        out: list[Sequence[float]] = [person_in_r(f) for f in track.frames.values()]
        for key, (t, p) in list(self.people[name].items()):
            if now - t > PEOPLE_TTL_S:
                del self.people[name][key]
            else:
                out.append(p)
        out.extend(extra)
        return out

    def _on_people(self, robot: str, key_expr: str, payload: bytes) -> None:
        try:
            msg = json.loads(payload)
            pts = [tuple(float(v) for v in p) for p in msg.get("people", [])]
        except (ValueError, TypeError, AttributeError):
            return
        now = time.monotonic()
        for i, p in enumerate(pts):
            if len(p) == 3 and all(math.isfinite(v) for v in p):
                self.people[robot][f"{key_expr}#{i}"] = (now, p)  # type: ignore[assignment]

    def _on_setpoint(self, robot: str, payload: bytes) -> None:
        now = time.monotonic()
        lease = self.leases.get(robot)
        try:
            msg = json.loads(payload)
            token, seq = msg["lease"], int(msg["seq"])
            p = [float(v) for v in msg["p"]]
            extra = [[float(v) for v in q] for q in msg.get("people", [])]
        except (ValueError, KeyError, TypeError):
            self.rejected += 1
            return
        if lease is None or not isinstance(token, str) or not secrets.compare_digest(token, lease.token):
            self.rejected += 1
            return
        if seq <= lease.seq or len(p) != 3 or any(len(q) != 3 for q in extra):
            self.rejected += 1  # replayed, reordered or malformed
            return
        wrap, track = self.robots[robot], self._engine_robot(robot)
        if track.mode not in SELECTABLE or track.owner is not None or wrap.flight != FlightState.FLYING:
            self.rejected += 1  # not hovering on its own here (landing, lost, stopped)
            return
        gate = self.gates[robot]
        if lease.last_sp is None:
            gate.reset(None if wrap.pose is None else wrap.pose.position, now)
        lease.seq, lease.last_sp = seq, now
        out = gate.apply(p, now, self._people_r(robot, now, extra))
        wrap.direct(Setpoint(now, out))
        self.accepted += 1
        self.fleet.setpoint_hook(robot, msg, now)

    async def _ctl(self, robot: str, verb: str, args: dict) -> dict:
        """One ctl query; the loop answers them one at a time, so leases are serial."""
        lease = self.leases.get(robot)
        token = args.get("lease")
        holds = lease is not None and isinstance(token, str) and secrets.compare_digest(token, lease.token)
        node, user = args.get("node"), args.get("user")
        if verb in ("acquire", "takeover"):
            if not isinstance(node, str) or not isinstance(user, str) or not node or not user:
                raise CommandError(f"{verb}: 'node' and 'user' (strings) are required")
            local = self._engine_robot(robot).owner
            if verb == "acquire":
                if lease is not None and (lease.node, lease.user) == (node, user):
                    return self._grant_reply(robot, lease)
                if lease is not None:
                    raise CommandError(f"robot {robot} is held by {lease.holder}")
                if local is not None:
                    raise CommandError(f"robot {robot} is held by {self.fleet.node}/{local}")
            else:
                if node not in self.fleet.config.operators:
                    raise CommandError(f"takeover: {node} has no operator role here")
                before = lease.holder if lease is not None else (f"{self.fleet.node}/{local}" if local else None)
                log.warning("robot %s taken over by %s/%s from %s", robot, node, user, before)
                if local is not None:
                    self.fleet.release_local(local, f"taken over by {node}/{user}")
                if lease is not None:
                    self._end(robot, "taken_over", by=f"{node}/{user}")
            new = Lease(node, user, secrets.token_hex(16), time.monotonic())
            self.leases[robot] = new
            self.robots[robot].remote_lease = True
            self.fleet.emit("granted", robot=robot, holder=new.holder, how=verb)
            return self._grant_reply(robot, new)
        if verb == "release":
            if not holds:
                raise CommandError(f"release: no lease of robot {robot} with that token")
            self._end(robot, "released")
            await self._hold(robot)
            return {"robot": robot, "released": True}
        if verb == "estop":  # anyone in the fleet may stop a robot
            reply = await self.sup.serve("estop", {"robot": robot})
            if lease is not None:
                self._end(robot, "revoked", reason="emergency stop")
            return {"robot": robot, "devices": reply.get("devices")}
        if lease is not None and not holds:
            raise CommandError(f"robot {robot} is held by {lease.holder}")
        if verb in ("takeoff", "land"):
            reply = await self.sup.serve(verb, {"robot": robot})
            if verb == "land" and lease is not None:
                self._end(robot, "released", reason="landing")
            return {"robot": robot, "devices": reply.get("devices")}
        action = {"hover": Hover(robot), "jump": Jump(robot)}.get(verb)
        if verb == "led":
            try:
                rgb = tuple(int(v) for v in args.get("rgb", (0, 0, 0)))
                action = RobotLed(robot, Led(rgb, LedMode(args.get("mode", "solid"))))  # type: ignore[arg-type]
            except (ValueError, TypeError) as exc:
                raise CommandError(f"led: {exc}") from None
        if action is None:
            raise CommandError(f"unknown verb {verb!r} (known: {', '.join(VERBS)})")
        task = self.sup.dispatch(action)
        if task is not None:
            await asyncio.wait_for(task, self.fleet.config.query_timeout_s * 0.8)
        return {"robot": robot, verb: "done"}

    def _grant_reply(self, robot: str, lease: Lease) -> dict:
        return {"robot": robot, "lease": lease.token, "holder": lease.holder, "epoch": self.fleet.epoch}

    def _end(self, robot: str, kind: str, **data: object) -> None:
        lease = self.leases.pop(robot, None)
        self.robots[robot].remote_lease = False
        if lease is not None:
            self.fleet.emit(kind, robot=robot, holder=lease.holder, **data)

    async def _hold(self, robot: str) -> None:
        if self.robots[robot].flight == FlightState.FLYING:
            task = self.sup.dispatch(Hover(robot))
            if task is not None:
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(task, 1.0)

    def holder_gone(self, node: str) -> None:
        """A fleet member's liveliness token went away: hold every robot it held."""
        for robot, lease in list(self.leases.items()):
            if lease.node == node:
                self._lost(robot, f"holder {node} is gone")

    def _lost(self, robot: str, reason: str) -> None:
        """The holder can no longer steer: hold now, revoke, apply the link-loss policy."""
        self.holds += 1
        self.last_hold[robot] = time.monotonic()
        self.sup.dispatch(Hover(robot))
        self._end(robot, "revoked", reason=reason)
        self.fleet.emit("hold", robot=robot, reason=reason, policy=self.sup.config.engine.safety.on_link_loss)
        log.warning("robot %s holds: %s", robot, reason)
        policy = self.sup.config.engine.safety.on_link_loss
        track = self._engine_robot(robot)
        if policy in ("land", "return") and track.mode in SELECTABLE:
            fx, t = Effects(), self.sup.clock()
            if policy == "return" and track.home_r is not None and track.pose is not None:
                self.sup.engine.core.start_return(fx, track, t)
            else:
                self.sup.engine.core.land_robot(fx, track, t)
            for a in fx.actions:
                self.sup.dispatch(a)
            for te, kind, data in fx.events:
                self.sup.event(kind, t_engine=te, **data)

    def tick(self, now: float) -> None:
        """Watchdog, local-owner conflicts, state publication."""
        hold_after = self.fleet.config.hold_after_s
        for robot, lease in list(self.leases.items()):
            if lease.last_sp is not None and now - lease.last_sp > hold_after:
                self._lost(robot, f"no setpoint from {lease.holder} for {now - lease.last_sp:.2f} s")
                continue
            local = self._engine_robot(robot).owner
            if local is not None:
                self.fleet.release_local(local, f"robot {robot} is leased to {lease.holder}")
            track = self._engine_robot(robot)
            if track.mode not in SELECTABLE and track.mode.value not in ("taking_off", "landed"):
                self._end(robot, "revoked", reason=f"robot is {track.mode}")
        self._publish(now)

    def state(self, robot: str, now: float) -> dict:
        wrap, track = self.robots[robot], self._engine_robot(robot)
        lease = self.leases.get(robot)
        owner = None
        if lease is not None:
            owner = {"node": lease.node, "user": lease.user, "since_s": now - lease.since}
        elif track.owner is not None:
            owner = {"node": self.fleet.node, "user": track.owner, "since_s": None}
        pose = None
        if wrap.pose is not None:
            pose = {"position": list(wrap.pose.position), "yaw": wrap.pose.yaw, "age_s": max(0.0, now - wrap.pose.t)}
        link = None
        if wrap.link is not None:
            link = {"state": str(wrap.link.state), "quality": wrap.link.quality, "detail": wrap.link.detail}
        battery = None if wrap.battery is None else {"fraction": wrap.battery.fraction, "volts": wrap.battery.volts}
        return {
            "node": self.fleet.node, "robot": robot, "epoch": self.fleet.epoch, "seq": self._seq.get(robot, 0),
            "pose": pose, "flight": str(wrap.flight), "link": link, "battery": battery,
            "mode": str(track.mode), "owner": owner,
        }  # fmt: skip

    def _publish(self, now: float) -> None:
        """Each robot's state at `state_hz`, the robots' phases spread over the period so one
        tick never serialises them all (a burst would delay the setpoints behind it)."""
        period = 1.0 / self.fleet.config.state_hz
        if not self._due:
            self._due = {r: now + i * period / len(self.robots) for i, r in enumerate(self.robots)}
        for robot, due in self._due.items():
            if now >= due:
                self._due[robot] = due + period if now - due < period else now + period
                self._seq[robot] = self._seq.get(robot, 0) + 1
                self.fleet.put(fleet_key(self.fleet.node, "robots", robot, "state"), dumps(self.state(robot, now)))
        if now - self._last_summary >= 1.0:
            self._last_summary = now
            self.fleet.put(fleet_key(self.fleet.node, "node"), dumps(self.summary()))

    def summary(self) -> dict:
        """Who this daemon is: its users (and what they fly), its robots and its remote robots."""
        users = {
            u.name: {"state": str(u.phase), "engaged_robot": u.robot, "stale": u.stale}
            for u in self.sup.engine.core.users.values()
        }
        remotes = {n: f"{r.node}/{r.robot}" for n, r in self.fleet.remotes.items()}
        return {"node": self.fleet.node, "epoch": self.fleet.epoch, "role": self.fleet.config.role,
                "users": users, "robots": sorted(self.robots), "remotes": remotes}  # fmt: skip


# -- the user's side ----------------------------------------------------------------------


class RemoteRobot:
    """A robot of another daemon, used like a local one (kind = "remote", uri = "node/robot").

    Telemetry is the robot daemon's published state, stamped on arrival with this daemon's
    monotonic clock; setpoints go out only while this daemon holds the robot's lease. The
    lease is taken when the engine engages a user (the engage jump asks for it first) and
    given back when the user releases."""

    def __init__(self, name: str, node: str, robot: str) -> None:
        self.name, self.node, self.robot = name, node, robot
        self.fleet: FleetNode | None = None
        self.lease: str | None = None
        self.lease_user: str | None = None
        self.lost: str | None = None  # why a lease ended without our asking
        self.epoch: str | None = None
        self.state: dict | None = None
        self.state_rx = -math.inf
        self.seq = 0
        self.sent = 0
        self.dropped = 0
        self.people: list[list[float]] = []
        self._attached = asyncio.Event()
        self._acquiring: asyncio.Future | None = None
        self.takeover_next = False  # the next lease request is a takeover (FleetNode.on_command)

    def attach(self, fleet: FleetNode) -> None:
        self.fleet = fleet
        self._attached.set()

    def key(self, *parts: str) -> str:
        return fleet_key(self.node, "robots", self.robot, *parts)

    async def run(self, sink: RobotSink) -> None:
        sink.on_link(LinkStatus(LinkState.CONNECTING, detail=f"fleet: waiting for {self.node}"))
        await self._attached.wait()
        assert self.fleet is not None
        loop = asyncio.get_running_loop()
        states: asyncio.Queue[dict] = asyncio.Queue(maxsize=64)

        def on_state(smp: zenoh.Sample) -> None:
            msg = _loads(smp.payload)
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(_put_latest, states, msg)

        sub = self.fleet.session.declare_subscriber(self.key("state"), on_state)
        link_ok: bool | None = None
        flight: FlightState | None = None
        battery_seen: object = None
        try:
            while True:
                try:
                    msg = await asyncio.wait_for(states.get(), STALE_STATE_S)
                except TimeoutError:
                    if link_ok is not False:
                        link_ok = False
                        sink.on_link(LinkStatus(LinkState.STALE, detail=f"fleet: no state from {self.node} for {STALE_STATE_S} s"))
                        self._lease_lost("robot daemon unreachable")
                    continue
                now = time.monotonic()
                self._on_state(msg, now)
                link = msg.get("link") or {}
                up = link.get("state") == "connected"
                if up != link_ok:
                    link_ok = up
                    flight = None  # the engine forgets the flight state of a lost robot: repeat it
                    sink.on_link(LinkStatus(LinkState.CONNECTED if up else LinkState.DISCONNECTED, quality=link.get("quality"), detail=f"fleet via {self.node}: {link.get('detail', '')}"))
                pose = msg.get("pose")
                if isinstance(pose, dict):
                    with contextlib.suppress(TypeError, ValueError):
                        sink.on_pose(Pose(now - float(pose.get("age_s") or 0.0), tuple(float(v) for v in pose["position"]), float(pose["yaw"])))
                with contextlib.suppress(ValueError):
                    fs = FlightState(msg.get("flight", "unknown"))
                    if fs != flight:
                        flight = fs
                        sink.on_flight_state(fs)
                b = msg.get("battery")
                seq = msg.get("seq")
                if isinstance(b, dict) and (battery_seen is None or (isinstance(seq, int) and seq % 25 == 0)):
                    battery_seen = seq
                    sink.on_battery(Battery(b.get("fraction"), b.get("volts")))
        finally:
            sub.undeclare()
            sink.on_link(LinkStatus(LinkState.DISCONNECTED, detail="stopped"))

    def _on_state(self, msg: dict, now: float) -> None:
        self.state, self.state_rx = msg, now
        epoch = msg.get("epoch")
        if self.epoch is not None and epoch != self.epoch:
            self._lease_lost(f"daemon {self.node} restarted")
        self.epoch = epoch
        owner = msg.get("owner")
        if self.lease is not None and self.fleet is not None and (
            not isinstance(owner, dict) or (owner.get("node"), owner.get("user")) != (self.fleet.node, self.lease_user)
        ):
            self._lease_lost(f"lease ended by {self.node}")

    def _lease_lost(self, why: str) -> None:
        if self.lease is not None:
            self.lease, self.lost = None, why

    # -- lease

    async def acquire(self, user: str, *, takeover: bool = False) -> None:
        """Ask the robot's daemon for the lease for `user`; DeviceError with its reason if not."""
        assert self.fleet is not None
        self._acquiring = asyncio.get_running_loop().create_future()
        try:
            reply = await self.fleet.query(self.key("ctl", "takeover" if takeover else "acquire"), {"node": self.fleet.node, "user": user})
        finally:
            self._acquiring.set_result(None)
            self._acquiring = None
        self.lease, self.lease_user, self.lost, self.seq = reply["lease"], user, None, 0
        self.epoch = reply.get("epoch", self.epoch)

    async def release(self) -> None:
        """Give the lease back (the robot holds)."""
        token, self.lease = self.lease, None
        if token is not None and self.fleet is not None:
            await self.fleet.query(self.key("ctl", "release"), {"lease": token})

    async def _ctl(self, verb: str, **args: object) -> None:
        if self.fleet is None:
            raise DeviceError(f"{self.name}: not in the fleet yet")
        if self._acquiring is not None:  # the engage jump is asking for the lease: after it
            await asyncio.shield(self._acquiring)
        await self.fleet.query(self.key("ctl", verb), {"lease": self.lease, **args})

    # -- Robot protocol

    async def takeoff(self, height: float) -> None:
        await self._ctl("takeoff")

    async def land(self) -> None:
        await self._ctl("land")
        self.lease = None

    def send_setpoint(self, setpoint: Setpoint) -> None:
        if self.lease is None or self.fleet is None:
            self.dropped += 1
            return
        self.seq += 1
        msg = {"lease": self.lease, "seq": self.seq, "p": list(setpoint.position), "people": self.people, "t": setpoint.t}
        self.fleet.put(self.key("setpoint"), dumps(msg), control=True)
        self.sent += 1

    def _theirs(self) -> bool:
        """Someone else holds this robot: hovering it or setting its LED is not ours to do."""
        owner = (self.state or {}).get("owner")
        return self.lease is None and isinstance(owner, dict) and self.fleet is not None and owner.get("node") != self.fleet.node

    async def hover(self) -> None:
        """Hold: through the robot's daemon, unless someone else holds it."""
        if not self._theirs():
            await self._ctl("hover")

    async def _ensure_lease(self) -> None:
        """The engine engaged a user here: take the lease for that user before acting."""
        assert self.fleet is not None
        if self._acquiring is not None:
            await asyncio.shield(self._acquiring)
        owner = self.fleet.owner_of(self.name)
        if owner is not None and (self.lease is None or self.lease_user != owner):
            takeover, self.takeover_next = self.takeover_next, False
            try:
                await self.acquire(owner, takeover=takeover)
            except DeviceError as exc:
                self.fleet.refused(self.name, owner, str(exc))
                raise

    async def jump(self) -> None:
        """The engage jump (after taking the lease)."""
        await self._ensure_lease()
        await self._ctl("jump")

    async def set_led(self, led: Led) -> None:
        await self._ensure_lease()
        if not self._theirs():
            await self._ctl("led", mode=str(led.mode), rgb=list(led.rgb))

    async def emergency_stop(self) -> None:
        await self._ctl("estop")
        self.lease = None


def _put_latest(q: asyncio.Queue, item: Any) -> None:
    if q.full():
        q.get_nowait()
    q.put_nowait(item)


def create_robot(cfg: dict, **_: Any) -> RemoteRobot:
    """A `RemoteRobot` from its `[[robots]]` table: `uri = "<node>/<robot>"`."""
    unknown = sorted(set(cfg) - {"name", "kind", "uri", "takeoff_height", "frame"})
    if unknown:
        raise ValueError(f"unknown key(s) for a remote robot: {', '.join(unknown)}")
    uri = str(cfg.get("uri", ""))
    node, sep, robot = uri.partition("/")
    if not sep or not node or not robot or "/" in robot or any(c in uri for c in "*$?#"):
        raise ValueError(f"uri: must be '<node>/<robot>' (the robot's daemon and its name there), got {uri!r}")
    return RemoteRobot(str(cfg["name"]), node, robot)


# -- the daemon's fleet session -----------------------------------------------------------


class FleetNode:
    """The Observer that puts one daemon in the fleet: session, server, remote robots.

    `on_setpoint(robot, msg, t)` (optional) sees every remote setpoint accepted here."""

    def __init__(self, node: str, config: FleetConfig) -> None:
        self.node = node
        self.config = config
        self.epoch = secrets.token_hex(4)
        self.session: zenoh.Session | None = None
        self.server: FleetServer | None = None
        self.remotes: dict[str, RemoteRobot] = {}
        self.sup: Any = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self.events: list[dict] = []
        self.on_setpoint: Any = None
        self._entities: list[Any] = []
        self._pending: set[asyncio.Task] = set()
        self._releasing: set[str] = set()
        self._people_at: dict[str, float] = {}
        self.discovered: set[str] = set()  # remote robots added by discovery, not configured
        self._gone: dict[str, float] = {}  # discovered robots whose token went away: forget when free

    @classmethod
    def from_config(cls, config: Any) -> FleetNode | None:
        """A FleetNode for a daemon Config with a `[fleet]` table, else None."""
        fc = parse_fleet(getattr(config, "raw", None))
        return None if fc is None else cls(config.node, fc)

    async def start(self, sup: Any) -> None:
        self.sup, self.loop = sup, asyncio.get_running_loop()
        try:
            self.session = s = await asyncio.to_thread(zenoh.open, self.config.zenoh())
        except Exception as exc:  # zenoh.ZError: one line that says what to check
            where = ", ".join(self.config.connect or self.config.listen)
            raise FleetJoinError(
                f"fleet: cannot join through {where}: {exc}; check that the router runs and, with "
                "TLS, that tls_ca/tls_cert/tls_key are this daemon's fleet certificate"
            ) from None
        local = {}
        for name, dev in list(sup.robots.items()):
            if isinstance(dev, RemoteRobot):
                dev.attach(self)
                self.remotes[name] = dev
            else:
                local[name] = sup.robots[name] = LeasedRobot(dev)
        self.server = FleetServer(self, sup, local)
        self._entities = self.server.declare(s)
        self._entities.append(s.liveliness().declare_subscriber(fleet_key("*", "alive"), self._on_alive))
        self._entities.append(s.declare_subscriber(fleet_key("*", "events"), self._on_event))
        self._entities.append(s.liveliness().declare_token(fleet_key(self.node, "alive")))
        for name in local:  # what discovery (here or elsewhere) finds
            self._entities.append(s.liveliness().declare_token(fleet_key(self.node, "robots", name, "alive")))
        if self.config.discover:
            key = fleet_key("*", "robots", "*", "alive")
            self._entities.append(s.liveliness().declare_subscriber(key, self._on_robot_alive, history=True))
        self._events_key = fleet_key(self.node, "events")
        log.info("fleet: %s joined (%d robots served, %d remote)", self.node, len(local), len(self.remotes))

    # -- thread hand-over

    def post(self, fn: Any, *args: Any) -> None:
        loop = self.loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(fn, *args)

    def answer(self, query: zenoh.Query, handler: Any, robot: str) -> None:
        """Answer a ctl query on the loop (serially) from the Zenoh thread."""
        verb = str(query.key_expr).rsplit("/", 1)[-1]
        try:
            loop = self.loop
            if loop is None or loop.is_closed():
                raise CommandError("daemon is not running")
            fut = asyncio.run_coroutine_threadsafe(handler(robot, verb, _loads(query.payload)), loop)
            body = {"ok": True, **fut.result(self.config.query_timeout_s)}
            query.reply(query.key_expr, dumps(body))
        except CommandError as exc:
            query.reply_err(dumps({"ok": False, "error": str(exc)}))
        except Exception as exc:  # noqa: BLE001 - one line to the asker, never a crash here
            query.reply_err(dumps({"ok": False, "error": f"{verb}: {type(exc).__name__}: {exc}"}))
        finally:
            query.drop()

    def put(self, key_expr: str, payload: str, *, control: bool = False) -> None:
        """Publish `payload`; a `control` message (a setpoint) goes express at real-time
        priority: not held back for Zenoh's batching, and ahead of state and events."""
        if self.session is None:
            return
        if control:
            self.session.put(key_expr, payload, express=True, priority=zenoh.Priority.REAL_TIME)
        else:
            self.session.put(key_expr, payload)

    async def query(self, key_expr: str, args: dict) -> dict:
        """A ctl query to another daemon; DeviceError with the robot daemon's reason if refused."""
        if self.session is None:
            raise DeviceError("fleet session is not open")
        session, timeout = self.session, self.config.query_timeout_s

        def ask() -> dict:
            for reply in session.get(key_expr, payload=dumps(args), timeout=timeout):
                if reply.ok is not None:
                    return _loads(reply.ok.payload)
                err = _loads(reply.err.payload)
                raise DeviceError(str(err.get("error") or "refused"))
            raise DeviceTimeout(f"no answer from {key_expr.split('/')[1]} within {timeout} s")

        return await asyncio.to_thread(ask)

    # -- lease bookkeeping for remote robots (on the loop)

    def owner_of(self, robot: str) -> str | None:
        track = self.sup.engine.core.robots.get(robot) if self.sup is not None else None
        return None if track is None else track.owner

    def refused(self, robot: str, user: str, why: str) -> None:
        self.emit_local("lease_refused", robot=robot, user=user, reason=why)
        self.release_local(user, f"lease refused: {why}")

    def release_local(self, user: str, reason: str) -> None:
        """Detach a local user from its robot (the user feels the release)."""
        eng = self.sup.engine
        u = eng.core.users.get(user)
        if u is None or u.robot is None:
            return
        fx, t = Effects(), self.sup.clock()
        eng.core.release(fx, u, t, reason=reason)
        for a in fx.actions:
            self.sup.dispatch(a)
        for te, kind, data in fx.events:
            self.sup.event(kind, t_engine=te, **data)
        self.emit_local("lease_lost", user=user, reason=reason)

    def emit(self, kind: str, **data: object) -> None:
        """A fleet event: on this daemon's event stream and on the fleet's."""
        self.emit_local(kind, **data)
        self.put(self._events_key, dumps({"t": time.monotonic(), "node": self.node, "kind": kind, "data": data}))

    def emit_local(self, kind: str, **data: object) -> None:
        self.events.append({"kind": kind, **data})
        if self.sup is not None:
            self.sup.event("fleet_" + kind, **data)

    def setpoint_hook(self, robot: str, msg: dict, t: float) -> None:
        if self.on_setpoint is not None:
            self.on_setpoint(robot, msg, t)

    def _on_alive(self, smp: zenoh.Sample) -> None:
        if smp.kind == zenoh.SampleKind.DELETE:
            node = str(smp.key_expr).split("/")[1]
            if self.server is not None:
                self.post(self.server.holder_gone, node)

    def _on_robot_alive(self, smp: zenoh.Sample) -> None:
        parts = str(smp.key_expr).split("/")
        self.post(self._robot_seen, parts[1], parts[4], smp.kind != zenoh.SampleKind.DELETE)

    def _robot_seen(self, node: str, robot: str, present: bool) -> None:
        """Discovery: another daemon's robot token appeared (use the robot here as
        `<node>.<robot>`) or went away (forget it once nobody here is engaged with it; until
        then its fleet link is stale, so the engine holds and releases it as for any lost link)."""
        if node == self.node or self.sup is None:
            return
        if not self.sup.running and self.loop is not None:  # devices not started yet: after them
            self.loop.call_later(0.1, self._robot_seen, node, robot, present)
            return
        name = f"{node}.{robot}"
        if any((rr.node, rr.robot) == (node, robot) for n, rr in self.remotes.items() if n not in self.discovered):
            return  # configured by hand
        if not present:
            if name in self.discovered:
                self._gone[name] = time.monotonic()
            return
        self._gone.pop(name, None)
        if name in self.remotes:
            return
        if name in self.sup.robots or name in self.sup.engine.core.users:
            self.emit_local("discovery_skipped", robot=f"{node}/{robot}", reason=f"the name {name} is taken here")
            return
        rr = RemoteRobot(name, node, robot)
        rr.attach(self)
        self.sup.add_robot(RobotSpec(name=name, kind="remote"), rr)
        self.remotes[name] = rr
        self.discovered.add(name)
        self.emit_local("discovered", robot=name, uri=f"{node}/{robot}")

    def _forget_gone(self) -> None:
        for name in list(self._gone):
            try:
                self.sup.remove_robot(name)
            except ValueError:
                continue  # engaged or localizing here: the stale link releases it first
            del self._gone[name]
            self.remotes.pop(name, None)
            self.discovered.discard(name)
            self.emit_local("forgotten", robot=name, reason="its daemon no longer announces it")

    def _on_event(self, smp: zenoh.Sample) -> None:
        msg = _loads(smp.payload)
        if msg.get("kind") in ("taken_over", "revoked"):
            self.post(self._remote_event, msg)

    def _remote_event(self, msg: dict) -> None:
        data = msg.get("data") or {}
        holder = str(data.get("holder", ""))
        for rr in self.remotes.values():
            if rr.node == msg.get("node") and rr.robot == data.get("robot") and rr.lease is not None and holder == f"{self.node}/{rr.lease_user}":
                rr._lease_lost(f"{msg.get('kind')}: {data.get('by') or data.get('reason')}")

    # -- Observer

    def on_input(self, t: float, kind: str, name: str, obj: object) -> None:
        return

    def on_events(self, events: Sequence[Any]) -> None:
        return

    def on_command(self, t: float, name: str, args: dict) -> None:
        """`engage` with `"takeover": true` on a remote robot takes it over (operator role)."""
        robot = args.get("robot")
        if name == "engage" and args.get("takeover") is True and isinstance(robot, str) and robot in self.remotes:
            self.remotes[robot].takeover_next = True

    def on_tick(self, t: float, snapshot: Any, actions: Sequence[Any]) -> None:
        now = time.monotonic()
        if self.server is not None:
            self.server.tick(now)
        if self._gone:
            self._forget_gone()
        for name, rr in self.remotes.items():
            owner = self.owner_of(name)
            if rr.lost is not None:
                why, rr.lost = rr.lost, None
                if owner is not None:
                    self.release_local(owner, why)
                continue
            if owner is None and rr.lease is not None and name not in self._releasing:
                self._spawn(name, rr.release())
            track = self.sup.engine.core.robots[name]
            if track.mode == RobotMode.LANDED and track.flight == FlightState.FLYING and track.contact_checked:
                self._adopt(name, track)
            rr.people = [list(person_in_r(f)) for f in track.frames.values()]
            if rr.people and now - self._people_at.get(name, -math.inf) >= 0.1:
                self._people_at[name] = now
                self.put(rr.key("people", self.node), dumps({"people": rr.people}))

    def _adopt(self, name: str, track: Any) -> None:
        """Another daemon took this remote robot off: here it is hovering on its own, not landed
        (the engine only learns of take-offs it asked for, or at first contact)."""
        fx, t = Effects(), self.sup.clock()
        self.sup.engine.core.set_mode(fx, track, RobotMode.AUTONOMOUS, t)
        for a in fx.actions:
            self.sup.dispatch(a)
        for te, kind, data in fx.events:
            self.sup.event(kind, t_engine=te, **data)
        self.sup.event("airborne", robot=name, adopted=True, by="fleet")

    def _spawn(self, name: str, coro: Any) -> None:
        self._releasing.add(name)

        async def run() -> None:
            try:
                await coro
            except DeviceError as exc:
                log.info("fleet: release of %s: %s", name, exc)
            finally:
                self._releasing.discard(name)

        task = asyncio.ensure_future(run())
        self._pending.add(task)
        task.add_done_callback(self._pending.discard)

    def close(self) -> None:
        for e in reversed(self._entities):
            with contextlib.suppress(Exception):
                e.undeclare()
        self._entities = []
        if self.session is not None:
            with contextlib.suppress(Exception):
                self.session.close()
            self.session = None


# -- access control on the fleet router ---------------------------------------------------

_DECLARE = ("declare_subscriber", "declare_queryable", "declare_liveliness_subscriber")


def _allow(rid: str, flow: str, messages: Sequence[str], keys: Sequence[str]) -> dict[str, Any]:
    return {"id": rid, "permission": "allow", "flows": [flow], "messages": list(messages), "key_exprs": list(keys)}


def fleet_access_control(
    daemons: Sequence[str], dashboards: Sequence[str] = (), operators: Sequence[str] = ()
) -> dict[str, Any]:
    """The router's Zenoh `access_control` section for a fleet, deny by default.

    Subjects are certificate common names (mTLS): each daemon's CN is its node name. A daemon
    may speak only for itself (its robots' state, its events, its ctl queryable, its liveliness
    token), may send setpoints and people to any robot and query any robot's ctl; only the
    robot's own daemon receives setpoints (so nobody else sees a lease token). Dashboards only
    read state, events and liveliness. Only `operators` may ask for a takeover (a payload's
    `node` is not authenticated, the certificate is). Which daemon's setpoints move a robot is
    decided by the robot's daemon (the lease token): an ACL is static, a lease is not.
    """
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    read = ["pointd/*/fleet/robots/*/state", "pointd/*/fleet/events", "pointd/*/fleet/node"]
    alive = ["pointd/*/fleet/alive", "pointd/*/fleet/robots/*/alive"]
    for d in daemons:
        mine = f"pointd/{d}/fleet"
        ids = [f"{d}-{i}" for i in range(8)]
        rules += [
            _allow(ids[0], "ingress", ["put"], [f"{mine}/robots/*/state", f"{mine}/events", f"{mine}/node", "pointd/*/fleet/robots/*/setpoint", f"pointd/*/fleet/robots/*/people/{d}"]),
            _allow(ids[1], "ingress", ["declare_subscriber"], [*read, f"{mine}/robots/*/setpoint", f"{mine}/robots/*/people/**"]),
            _allow(ids[2], "ingress", ["declare_queryable", "reply"], [f"{mine}/robots/*/ctl/*"]),
            _allow(ids[3], "ingress", ["query"], [f"pointd/*/fleet/robots/*/ctl/{v}" for v in VERBS if v != "takeover" or d in operators]),
            _allow(ids[4], "ingress", ["liveliness_token"], [f"{mine}/alive", f"{mine}/robots/*/alive"]),
            _allow(ids[5], "ingress", ["declare_liveliness_subscriber", "liveliness_query"], alive),
            _allow(ids[6], "egress", ["put"], [*read, f"{mine}/robots/*/setpoint", f"{mine}/robots/*/people/**"]),
            _allow(ids[7], "egress", ["query", "reply", "liveliness_token", *_DECLARE], ["pointd/*/fleet/**"]),
        ]
        subjects.append({"id": f"cn-{d}", "cert_common_names": [d]})
        policies.append({"id": f"daemon-{d}", "rules": ids, "subjects": [f"cn-{d}"]})
    if dashboards:
        rules += [
            _allow("dash-in", "ingress", ["declare_subscriber"], read),
            _allow("dash-alive", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], alive),
            _allow("dash-out", "egress", ["put", "liveliness_token", *_DECLARE], [*read, *alive]),
        ]
        subjects.append({"id": "dashboards", "cert_common_names": list(dashboards)})
        policies.append({"id": "dashboards", "rules": ["dash-in", "dash-alive", "dash-out"], "subjects": ["dashboards"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


class NoFleet(LookupError):
    """No fleet daemon's liveliness token is visible through this session."""


FLEET_MSG_BYTES = 256 * 1024
"""A node summary or robot state larger than this is dropped (a robot state is < 1 kB)."""


class FleetView:
    """The fleet as it describes itself, kept current from Zenoh (Zenoh's threads write, any
    thread reads `snapshot()`): daemons alive (liveliness tokens, with history, so tokens
    declared before this view count), their 1 Hz summaries, every robot's latest state and the
    last lease events. A daemon whose token goes away is dropped with its robots. Payloads are
    untrusted: size- and depth-checked like `pointctl watch`'s state, dropped (and counted)
    when malformed. For `pointctl status/watch --fleet` and dashboards."""

    def __init__(self, session: zenoh.Session, events: int = 6) -> None:
        self._lock = threading.Lock()
        self.alive: set[str] = set()
        self.nodes: dict[str, dict] = {}
        self.robots: dict[str, dict] = {}
        self.events: deque[dict] = deque(maxlen=events)
        self.dropped = 0
        self._subs = [
            session.liveliness().declare_subscriber(fleet_key("*", "alive"), self._on_alive, history=True),
            session.declare_subscriber(fleet_key("*", "node"), self._on_node),
            session.declare_subscriber(fleet_key("*", "robots", "*", "state"), self._on_robot),
            session.declare_subscriber(fleet_key("*", "events"), self._on_event),
        ]

    def _msg(self, smp: zenoh.Sample) -> dict | None:
        try:
            return loads_object(smp.payload.to_bytes(), max_bytes=FLEET_MSG_BYTES, max_depth=MAX_STATE_DEPTH)
        except PayloadError:
            with self._lock:
                self.dropped += 1
            return None

    def _on_alive(self, smp: zenoh.Sample) -> None:
        node = str(smp.key_expr).split("/")[1]
        with self._lock:
            if smp.kind == zenoh.SampleKind.DELETE:
                self.alive.discard(node)
                self.nodes.pop(node, None)
                for name in [n for n, st in self.robots.items() if st.get("node") == node]:
                    del self.robots[name]
            else:
                self.alive.add(node)

    def _on_node(self, smp: zenoh.Sample) -> None:
        msg = self._msg(smp)
        if msg is not None and msg.get("node") == str(smp.key_expr).split("/")[1]:
            with self._lock:
                self.nodes[msg["node"]] = msg

    def _on_robot(self, smp: zenoh.Sample) -> None:
        msg = self._msg(smp)
        parts = str(smp.key_expr).split("/")
        if msg is not None and (msg.get("node"), msg.get("robot")) == (parts[1], parts[4]):
            with self._lock:
                self.robots[f"{parts[1]}/{parts[4]}"] = msg

    def _on_event(self, smp: zenoh.Sample) -> None:
        msg = self._msg(smp)
        if msg is not None and isinstance(msg.get("kind"), str):
            with self._lock:
                self.events.append(msg)

    def complete(self) -> bool:
        """Every live daemon has sent its summary and every robot it serves its state."""
        with self._lock:
            served = {f"{n}/{r}" for n, info in self.nodes.items() for r in info.get("robots", []) if isinstance(r, str)}
            return bool(self.alive) and self.alive <= set(self.nodes) and served <= set(self.robots)

    def snapshot(self) -> dict:
        """{"alive": [...], "nodes": {...}, "robots": {...}, "events": [...], "dropped": n} (copies)."""
        with self._lock:
            return {"alive": sorted(self.alive), "nodes": dict(self.nodes), "robots": dict(self.robots),
                    "events": list(self.events), "dropped": self.dropped}  # fmt: skip

    def close(self) -> None:
        for sub in self._subs:
            with contextlib.suppress(Exception):
                sub.undeclare()
        self._subs = []


def collect_fleet(session: zenoh.Session, wait_s: float = 1.2) -> dict:
    """What the fleet says about itself within `wait_s` (blocking): daemons alive, their
    summaries and every robot's latest state. For `pointctl status --fleet` and dashboards."""
    view = FleetView(session)
    try:
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline and not view.complete():
            time.sleep(0.05)
        snap = view.snapshot()
    finally:
        view.close()
    return {k: snap[k] for k in ("alive", "nodes", "robots")}


def _txt(v: Any, n: int = 40) -> str:
    text = str(v)
    return text if len(text) <= n else text[: n - 3] + "..."


def _dict(v: Any) -> dict:
    return v if isinstance(v, dict) else {}


def render_fleet(seen: Mapping[str, Any], *, events: bool = False) -> list[str]:
    """`pointctl status --fleet` / `watch --fleet`: one line per daemon (its users and what they
    fly, its robots, the remote robots it uses) and per robot (mode, flight, link, battery,
    owner); with `events`, the last lease events. Any field may be missing or of a wrong type
    (it shows as ? or -)."""
    lines = []
    for node in seen.get("alive", []):
        info = _dict(seen.get("nodes", {}).get(node))
        users = ", ".join(
            f"{_txt(u)} ({_txt(_dict(v).get('state'))}{' -> ' + _txt(_dict(v)['engaged_robot']) if _dict(v).get('engaged_robot') else ''})"
            for u, v in sorted(_dict(info.get("users")).items())
        )
        robots = info.get("robots") if isinstance(info.get("robots"), list) else []
        remotes = ", ".join(f"{_txt(n)}={_txt(uri)}" for n, uri in sorted(_dict(info.get("remotes")).items()))
        lines.append(f"daemon {_txt(node)}: users {users or 'none'}; robots {', '.join(_txt(r) for r in robots) or 'none'}"
                     + (f"; remote {remotes}" if remotes else ""))  # fmt: skip
    for name, st in sorted(seen.get("robots", {}).items()):
        st = _dict(st)
        o = st.get("owner")
        owner = "free" if not o else f"{_txt(_dict(o).get('node'))}/{_txt(_dict(o).get('user'))}"
        link = _dict(st.get("link")).get("state", "?") if st.get("link") is not None else "-"
        frac = _dict(st.get("battery")).get("fraction")
        battery = f"{frac:.0%}" if isinstance(frac, int | float) and not isinstance(frac, bool) and 0 <= frac <= 1 else "-"
        lines.append(f"robot {_txt(name)}: {_txt(st.get('mode'))} ({_txt(st.get('flight'))}), link {_txt(link)}, "
                     f"battery {battery}, owner {owner}")  # fmt: skip
    if events:
        for ev in seen.get("events", []):
            data = _dict(ev.get("data"))
            detail = ", ".join(f"{k} {_txt(v)}" for k, v in sorted(data.items()) if k != "robot")
            lines.append(f"event {_txt(ev.get('node'))}/{_txt(data.get('robot'))}: {_txt(ev.get('kind'))} ({detail})")
        if seen.get("dropped"):
            lines.append(f"({seen['dropped']} fleet messages dropped: too large or malformed)")
    return lines


def watch_fleet(session: zenoh.Session, *, rate: float = 5.0, count: int = 0, first_within: float = 2.0) -> Iterator[str]:
    """`pointctl watch --fleet`: the fleet's text (render_fleet with its lease events) each time
    it changes, at most `rate` times a second, `count` times (0: until closed). The first is
    drawn once every live daemon has described itself (or after `first_within` s); NoFleet if
    no daemon is alive by then."""
    view = FleetView(session)
    try:
        t0, last, shown, drawn = time.monotonic(), None, 0, -math.inf
        while count == 0 or shown < count:
            time.sleep(min(0.05, 1.0 / rate))
            now = time.monotonic()
            if shown == 0 and not view.complete() and now - t0 < first_within:
                continue
            snap = view.snapshot()
            if shown == 0 and not snap["alive"]:
                raise NoFleet(f"no fleet daemon's liveliness token seen within {first_within} s")
            text = "\n".join([f"fleet: {len(snap['alive'])} daemons, {len(snap['robots'])} robots", *render_fleet(snap, events=True)])
            if text == last or now - drawn < 1.0 / rate:
                continue
            last, drawn, shown = text, now, shown + 1
            yield text
    finally:
        view.close()
