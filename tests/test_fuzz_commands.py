"""Fuzz the operator command path: Zenoh payloads and `Engine.command` (issue 6, "Bad input").

* `fuzz_command_payloads`: 10,000 query payloads (mutated JSON and random bytes)
  and key expressions go through `Bus._serve`, the function the Zenoh queryable
  calls, with a real event loop in another thread running the engine, as in the
  daemon. Among them the cases that found the intake bugs: nesting deep but within
  the limit (must be parsed), past it (refused before decoding), objects past the
  size limit (refused unread), and late commands, sent past their deadline (must be
  dropped: the engine never sees them). It must always answer `(ok, body)`: on success a dict that `bus.dumps`
  turns into strict JSON, on refusal a reason string; a reason of the form
  "<name> failed: <Exception>" means the engine raised something other than
  `CommandError` and is counted (tests/test_found_bugs.py asserts there are none).
* `fuzz_engine_commands`: 10,000 commands with structure-aware random arguments
  are issued straight into `Engine.command` during randomized flying sessions
  (`tests.test_safety_invariants.Session`): only a JSON-able reply or
  `CommandError` may come out, and the safety invariants still hold.
"""

from __future__ import annotations

import asyncio
import json
import math
import random
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from benchmarks.fuzz import Mutator, quiet
from pointd.core.engine import COMMANDS, CommandError, Engine
from pointd.runtime.bus import Bus, dumps, key, parse_args
from pointd.runtime.wire import MAX_COMMAND_BYTES, MAX_COMMAND_DEPTH, CommandMeta
from tests.test_safety_invariants import ROBOT, USER, Session

N_INPUTS = 10_000
N_EXAMPLES = 1_000
NODE = "fuzz"

pytestmark = pytest.mark.timeout(90)

ARG_KEYS = ("user", "robot", "surface", "height", "x")
NAMES = (*COMMANDS, "", "status/extra", "unknown", "STATUS", "estop ", "../status")


def _json_value(rng: random.Random, depth: int = 0) -> Any:
    """A random JSON value, biased to the names and surfaces the engine knows."""
    choice = rng.randrange(10 if depth < 2 else 7)
    if choice == 0:
        return rng.choice((USER, ROBOT, "cylinder", "hplane", "", "nobody", "ü" * 3))
    if choice == 1:
        return rng.choice((0, 1, -1, 2**63, 1.5, math.nan, math.inf, -0.0))
    if choice == 2:
        return rng.choice((True, False, None))
    if choice in (3, 4, 5, 6):
        return rng.choice((USER, ROBOT, "hplane", "cylinder"))
    if choice == 7:
        return [_json_value(rng, depth + 1) for _ in range(rng.randint(0, 3))]
    return {rng.choice(ARG_KEYS): _json_value(rng, depth + 1) for _ in range(rng.randint(0, 3))}


def random_args(rng: random.Random) -> dict:
    """A random argument object for a command."""
    return {rng.choice(ARG_KEYS): _json_value(rng) for _ in range(rng.randint(0, 3))}


def check_reply(name: str, reply: object) -> None:
    """A successful command answers a JSON-able dict with ok=True."""
    assert isinstance(reply, dict) and reply.get("ok") is True, (name, reply)
    json.loads(dumps(reply))  # strict JSON on the wire


def issue(engine: Engine, name: str, args: dict, t: float, counts: dict) -> None:
    """One command into the engine; count the outcome, anything but CommandError escapes."""
    try:
        reply = engine.command(name, args, t)
    except CommandError as exc:
        assert str(exc), "a refusal must say why"
        counts["refused"] += 1
        return
    except Exception as exc:  # an engine bug: counted here, asserted in test_found_bugs.py
        counts["escaped"] += 1
        counts.setdefault("first_escape", f"{name} {args!r}: {type(exc).__name__}: {exc}")
        return
    check_reply(name, reply)
    counts["ok"] += 1


def fuzz_engine_commands(n: int, seed: int) -> dict:
    """`n` random commands into engines of randomized flying sessions; invariants must hold."""
    rng = random.Random(seed)
    counts = {"fed": 0, "ok": 0, "refused": 0, "escaped": 0, "sessions": 0}
    violations = []
    with quiet("pointd"):
        _command_sessions(n, seed, rng, counts, violations)
    assert not violations, f"safety broken under command fuzzing: {violations[0]}"
    return counts


def _command_sessions(
    n: int, seed: int, rng: random.Random, counts: dict, violations: list
) -> None:
    while counts["fed"] < n:
        session = Session(seed * 7919 + counts["sessions"], duration_s=2.0)
        counts["sessions"] += 1
        k = 0
        while k * 0.02 < session.duration and counts["fed"] < n:
            t = k * 0.02
            session.step(t, k)
            k += 1
            for _ in range(min(rng.randint(0, 6), n - counts["fed"])):
                name = rng.choice(NAMES) if rng.random() < 0.2 else rng.choice(COMMANDS)
                if name in ("estop", "land") and rng.random() < 0.8:
                    name = "status"  # keep most sessions flying
                args: Any = random_args(rng) if rng.random() < 0.95 else _json_value(rng)
                issue(session.engine, name, args, t, counts)
                counts["fed"] += 1
            # the monitor sees the commands' events with the pose they were decided on
            known_h = session.engine.core.robots[ROBOT].position_h(USER)
            session.monitor.on_events(session.engine.drain_events(), known_h)
        violations += session.monitor.violations


# -- Zenoh payloads through Bus._answer ---------------------------------------------------------


@contextmanager
def running_bus(engine: Engine) -> Iterator[Bus]:
    """A Bus wired as the daemon wires it (handler on an event loop thread), without Zenoh."""
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    bus = Bus(NODE)
    clock = iter(range(10**9))
    bus._loop = loop
    bus.handled = 0

    def handler(name: str, args: dict) -> dict:
        bus.handled += 1
        return engine.command(name, args, next(clock) * 0.02)

    bus._handler = handler
    try:
        yield bus
    finally:
        loop.call_soon_threadsafe(loop.stop)
        thread.join(5)
        loop.close()


class _Payload:
    """What `zenoh.Query.payload` offers the bus: `to_bytes()`."""

    def __init__(self, data: bytes) -> None:
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data

    def __len__(self) -> int:
        return len(self._data)


PAYLOAD_SEEDS = [
    b"",
    b"{}",
    b'{"robot":"r"}',
    b'{"user":"u","surface":"hplane"}',
    b'{"user":"u","robot":"r"}',
    b'{"robot":["r"]}',
    b'{"surface":null}',
    b"[1,2,3]",
    b'"status"',
    b"null",
    b'{"a":NaN,"b":Infinity}',
    b'{"user":{"x":[1,{"y":2}]}}',
    '{"user":"ü"}'.encode(),
]


def _answer(
    bus: Bus, name: str, data: bytes | None, counts: dict, meta: CommandMeta | None = None
) -> str | None:
    """One payload through the bus; the refusal reason (None when answered ok)."""
    meta = meta if meta is not None else CommandMeta("fuzz", time.time(), 2.0)
    payload = None if data is None else _Payload(data)
    ok, body = bus._serve(
        bus._command_name(key(NODE, "cmd", name)), payload, meta, time.monotonic()
    )
    if ok:
        check_reply(name, body)
        counts["ok"] += 1
        return None
    if isinstance(body, tuple):  # (reason, partial result)
        body = body[0]
    assert isinstance(body, str) and body, body
    json.loads(dumps({"ok": False, "error": body}))
    if " failed: " in body:  # the engine raised something other than CommandError
        counts["internal_errors"] += 1
        counts.setdefault("first_internal", f"{name} {data!r}: {body}")
    else:
        counts["refused"] += 1
    return body


def _nested(depth: int, leaf: bytes = b"0") -> bytes:
    return b"[" * depth + leaf + b"]" * depth


def _intake_case(bus: Bus, rng: random.Random, counts: dict) -> None:
    """One of the inputs that found the intake bugs, with the outcome it must have."""
    kind = rng.choice(("deep_ok", "deep", "huge", "late"))
    counts[f"{kind}_fed"] = counts.get(f"{kind}_fed", 0) + 1
    if kind == "deep_ok":  # deep but within the limit: parsed, the engine decides
        depth = rng.randint(1, MAX_COMMAND_DEPTH - 1)
        data = b'{"robot": "r", "extra": ' + _nested(depth) + b"}"
        why = _answer(bus, "status", data, counts)
        assert why is None or "nests" not in why, why
    elif kind == "deep":  # past the limit, parseable or not (the 900-deep takeoff)
        depth = rng.choice((MAX_COMMAND_DEPTH + 1, 900, 20_000))
        data = b'{"robot": "r", "extra": ' + _nested(depth) + b"}"
        before = bus.handled
        why = _answer(bus, rng.choice(("takeoff", "status")), data, counts)
        assert why is not None and "nests deeper" in why and bus.handled == before, why
    elif kind == "huge":  # past the size limit: refused before it is read
        pad = b"x" * rng.choice((MAX_COMMAND_BYTES, 1_000_000, 9_000_000))
        data = b'{"robot": "r", "pad": "' + pad + b'"}'
        before = bus.handled
        why = _answer(bus, "status", data, counts)
        assert why is not None and "allowed" in why and bus.handled == before, why
    else:  # sent past its deadline: dropped, never run
        late = CommandMeta("fuzz", time.time() - rng.uniform(1.1, 60.0), 1.0)
        before = bus.handled
        why = _answer(bus, rng.choice(("takeoff", "land", "status")), b"{}", counts, late)
        assert why is not None and "expired" in why and bus.handled == before, why
    counts[f"{kind}_as_expected"] = counts.get(f"{kind}_as_expected", 0) + 1


def fuzz_command_payloads(n: int, seed: int) -> dict:
    """`n` payloads through `Bus._answer` on a running engine; count every outcome."""
    from pointd.sim.scenarios import study3d

    engine = Engine(study3d().engine_config())
    gen = Mutator(PAYLOAD_SEEDS, seed=seed, max_random=40)
    rng = random.Random(seed + 9)
    counts = {"fed": 0, "ok": 0, "refused": 0, "internal_errors": 0, "parse_escaped": 0}
    with running_bus(engine) as bus, quiet("pointd"):
        for _ in range(n):
            data = gen.generate()
            if rng.random() < 0.3:  # well-formed JSON with random arguments
                data = json.dumps(random_args(rng)).encode()
            elif rng.random() < 0.02:
                data = rng.choice((b"[", b'{"a":')) * rng.randint(2000, 50_000)  # deep nesting
            name = rng.choice(NAMES) if rng.random() < 0.3 else rng.choice(("status", "workspace"))
            counts["fed"] += 1
            if rng.random() < 0.03:
                _intake_case(bus, rng, counts)
                continue
            try:
                _answer(bus, name, data if rng.random() < 0.98 else None, counts)
            except RecursionError:  # a parse_args bug: asserted in tests/test_found_bugs.py
                counts["parse_escaped"] += 1
    return counts


STATE_SEEDS = [
    b'{"t": 1.0, "daemon": {"node": "n"}, "users": {"u": {"state": "idle", "link": {"state":'
    b' "connected"}, "battery": {"fraction": 0.5}}}, "robots": {"r": {"pose": {"position":'
    b' [1, 2, 3]}, "flight_state": "flying"}}, "localization": {"r": {"residual_deg": 1.5}}}',
    b'{"t": "x"}',
    b"[1, 2]",
    b"\xff\xfe",
    b'{"users": [], "robots": "r", "localization": {"r": 3}}',
    b'{"daemon": 1, "users": {"u": {"battery": {"fraction": 1e308}}}}',
]


def fuzz_state_payloads(n: int, seed: int) -> dict:
    """`n` state samples as `pointctl watch` decodes and draws them: mutated snapshots, deep
    and huge ones; each is refused (PayloadError) or drawn, never anything else."""
    from pointd.cli.pointctl import render_state
    from pointd.runtime.wire import MAX_STATE_BYTES, MAX_STATE_DEPTH, PayloadError, loads_object

    gen = Mutator(STATE_SEEDS, seed=seed, max_random=64)
    rng = random.Random(seed + 3)
    counts = {"fed": 0, "drawn": 0, "refused": 0}
    for _ in range(n):
        data = gen.generate()
        roll = rng.random()
        if roll < 0.02:
            data = b'{"users": ' + _nested(rng.choice((MAX_STATE_DEPTH - 2, 5_000))) + b"}"
        elif roll < 0.03:
            data = b'{"t": "' + b"x" * rng.choice((1000, MAX_STATE_BYTES + 1)) + b'"}'
        counts["fed"] += 1
        try:
            state = loads_object(data, max_bytes=MAX_STATE_BYTES, max_depth=MAX_STATE_DEPTH)
        except PayloadError:
            counts["refused"] += 1
            continue
        assert render_state(state).startswith("pointd ")
        counts["drawn"] += 1
    return counts


def payload_target() -> Callable[[bytes], None]:
    """A one-input callable for atheris: parse_args returns a dict or raises CommandError."""

    def target(data: bytes) -> None:
        try:
            assert isinstance(parse_args(data), dict)
        except CommandError:
            pass

    return target


# -- tests ----------------------------------------------------------------------------------


def test_command_payload_fuzz():
    counts = fuzz_command_payloads(N_INPUTS, seed=6)
    assert counts["fed"] == N_INPUTS
    outcomes = counts["ok"] + counts["refused"] + counts["internal_errors"]
    assert outcomes + counts["parse_escaped"] == N_INPUTS
    assert counts["ok"] > 500 and counts["refused"] > N_INPUTS // 2
    for kind in ("deep_ok", "deep", "huge", "late"):  # each intake case ran, as it must
        assert counts[f"{kind}_fed"] > 20 and counts[f"{kind}_as_expected"] == counts[f"{kind}_fed"]


def test_state_payload_fuzz():
    counts = fuzz_state_payloads(N_INPUTS, seed=6)
    assert counts["fed"] == N_INPUTS == counts["drawn"] + counts["refused"]
    assert counts["drawn"] > 100 and counts["refused"] > 100


def test_engine_command_fuzz():
    counts = fuzz_engine_commands(N_INPUTS, seed=6)
    assert counts["fed"] == N_INPUTS == counts["ok"] + counts["refused"] + counts["escaped"]
    assert counts["ok"] > 1000 and counts["refused"] > 1000


@settings(max_examples=N_EXAMPLES, derandomize=True, deadline=None, database=None)
@given(payload=st.binary(max_size=64) | st.text(max_size=64).map(str.encode))
def test_parse_args_total(payload):
    try:
        args = parse_args(payload)
    except CommandError as exc:
        assert str(exc)
        return
    assert isinstance(args, dict)
    if not payload:
        assert args == {}
    else:  # exactly what the JSON says (compared as text: NaN != NaN)
        assert json.dumps(json.loads(payload), sort_keys=True) == json.dumps(args, sort_keys=True)


@settings(max_examples=N_EXAMPLES, derandomize=True, deadline=None, database=None)
@given(
    name=st.sampled_from(COMMANDS),
    args=st.dictionaries(
        st.sampled_from(ARG_KEYS),
        st.text(max_size=8) | st.integers() | st.none() | st.booleans(),
        max_size=3,
    ),
)
def test_engine_command_hashable_args(name, args):
    """With hashable (scalar) argument values the engine keeps its contract today."""
    from pointd.sim.scenarios import identify

    engine = Engine(identify().engine_config())
    try:
        reply = engine.command(name, args, 0.0)
    except CommandError:
        return
    check_reply(name, reply)
