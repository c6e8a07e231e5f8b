"""What crosses the bus, below both its users: key expressions, Zenoh configs, JSON payloads.

`pointd.runtime.bus` (the daemon's side) and `pointd.runtime.security` and `pointctl` (the
clients' side) share these, so both ends agree on keys, endpoints, scouting and encoding.

Everything read off the bus is untrusted: `loads_object` bounds size and nesting before it
decodes (a 900-deep or 9 MB payload is refused in microseconds, without holding the GIL for
long), and never raises anything but `PayloadError`. State and event samples are signed with a
per-run Ed25519 key (`Signer`, in the sample's attachment, with a sequence number against
replay); the public key is in the daemon's `status` reply, which only the daemon can give (no
one else may declare a queryable under pointd/, see pointd.runtime.security), and subscribers
drop what fails `Verifier`. Commands carry `CommandMeta` in their attachment: who sent them
(as the client says) and the deadline after which the client no longer waits.
"""

from __future__ import annotations

import json
import math
import os
import pwd
import re
import socket
import struct
import time
from collections.abc import Sequence
from contextvars import ContextVar
from dataclasses import dataclass
from typing import Any

import msgspec
import zenoh
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import (
    Ed25519PrivateKey,
    Ed25519PublicKey,
)

from pointd.core.engine import CommandError

MAX_COMMAND_BYTES = 16 * 1024
"""A command's arguments are a handful of names and numbers; anything larger is refused unread."""
MAX_COMMAND_DEPTH = 8
MAX_BUS_MESSAGE_BYTES = 256 * 1024
"""What the daemon's bus session reassembles at most (`limit_intake`): it only receives
commands (MAX_COMMAND_BYTES); anything up to one 64 KiB batch is not fragmented and not capped."""
MAX_FLEET_MESSAGE_BYTES = 1024 * 1024
"""What a fleet session reassembles at most: the largest message in `pointd sim fleet` (three
daemons) is a robot's state, 417 bytes; a daemon's 1 Hz `node` message grows by ~100 bytes per
user or robot, so this leaves room for thousands."""
MAX_POSE_MESSAGE_BYTES = 256 * 1024
"""What an external pose source's session reassembles at most (a pose message is <= 4 KiB)."""
MAX_STATE_BYTES = 4 * 1024 * 1024
"""A state snapshot of a large fleet stays far below this; subscribers skip what is larger."""
MAX_STATE_DEPTH = 32
DAEMON_COMMANDS = ("logs", "stop")
"""Commands the daemon answers itself (not the engine): its recent log, a clean stop."""


class PayloadError(CommandError):
    """A payload that is too large, too deep, not JSON, or not a JSON object."""


SCHEMA_VERSION = 1
"""Major version of the bus messages (docs/bus.md, schemas/); bumped on an incompatible change."""


def versioned(message: dict) -> dict:
    """`message` with the schema version first: every state, event and reply carries it."""
    return {"schema": SCHEMA_VERSION, **message}


def key(node: str, *parts: str) -> str:
    """The key expression `pointd/<node>/<parts...>`."""
    return "/".join(("pointd", node, *parts))


def zenoh_config(
    mode: str,
    *,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    multicast_scouting: bool = False,
    base_file: str | None = None,
) -> zenoh.Config:
    """A Zenoh config for the daemon (listen) or a client (connect), scouting off by default.

    `base_file` is a Zenoh JSON5 config (TLS, authentication, access control) that the mode,
    endpoints and scouting given here are laid over.
    """
    cfg = zenoh.Config.from_file(base_file) if base_file else zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
    return cfg


_RX_MAX = "transport/link/rx/max_message_size"
_SHM = "transport/shared_memory/enabled"
_ZENOH_DEFAULTS = zenoh.Config()


def limit_intake(cfg: zenoh.Config, max_message_bytes: int) -> zenoh.Config:
    """Make `cfg`'s session refuse what no peer of it has reason to send, inside Zenoh.

    A message larger than one batch (64 KiB) arrives in fragments; past `max_message_bytes`
    Zenoh drops it during reassembly and keeps the link (eclipse-zenoh/zenoh,
    io/zenoh-transport/src/common/defragmentation.rs `DefragBuffer::push`, and
    unicast/universal/rx.rs `handle_fragment`: "Defrag errors don't close transport"), so it
    never reaches a callback, is never assembled, never taken into Python. Shared memory is
    turned off because it bypasses that cap: with it on, a local sender hands over any message
    above 3 KiB as a reference into a segment of its own (`transport/shared_memory/
    transport_optimization`), which the receiver maps whole, and which the sender can still
    write to after it was checked. A value set in the base config file (`bus.zenoh_config`)
    for either key wins.
    """
    if cfg.get_json(_RX_MAX) == _ZENOH_DEFAULTS.get_json(_RX_MAX):
        cfg.insert_json5(_RX_MAX, json.dumps(int(max_message_bytes)))
    if cfg.get_json(_SHM) == _ZENOH_DEFAULTS.get_json(_SHM):
        cfg.insert_json5(_SHM, "false")
    return cfg


def _jsonable(obj: object) -> Any:
    """json.dumps fallback: numpy arrays/scalars, enums, tuples-as-lists, dataclasses."""
    tolist = getattr(obj, "tolist", None)
    if callable(tolist):
        return tolist()
    value = getattr(obj, "value", None)
    if isinstance(value, str | int | float):
        return value
    fields = getattr(obj, "__dataclass_fields__", None)
    if fields is not None:
        return {name: getattr(obj, name) for name in fields}
    return str(obj)


_ENCODER = msgspec.json.Encoder(enc_hook=_jsonable)


def dumps(obj: object) -> str:
    """Strict JSON (NaN/inf become null) with numpy and enum support.

    msgspec encodes the state snapshot (published 20 times a second) several times faster
    than json.dumps, and writes NaN and inf as null itself."""
    return _ENCODER.encode(obj).decode()


_STRINGS = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"')
_BRACKETS = re.compile(rb"[\[\]{}]")


def nesting_depth(data: bytes, limit: int) -> int:
    """How deep `data`'s JSON arrays/objects nest, counted without decoding; stops past `limit`."""
    depth = worst = 0
    for m in _BRACKETS.finditer(_STRINGS.sub(b'""', data)):
        if m.group() in (b"[", b"{"):
            depth += 1
            if depth > worst:
                worst = depth
                if worst > limit:
                    break
        else:
            depth -= 1
    return worst


def loads_object(
    data: bytes | None, *, max_bytes: int, max_depth: int, what: str = "payload"
) -> dict:
    """Decode untrusted JSON that must be an object, within size and nesting bounds.

    Raises only PayloadError, whose message says what was wrong; empty means {}.
    """
    if not data:
        return {}
    if len(data) > max_bytes:
        raise PayloadError(f"{what} is {len(data)} bytes, more than the {max_bytes} allowed")
    data = bytes(data)
    if nesting_depth(data, max_depth) > max_depth:
        raise PayloadError(f"{what} nests deeper than {max_depth} levels")
    try:
        obj = json.loads(data.decode("utf-8"))
    except ValueError as exc:  # bad UTF-8, bad JSON, or an integer past int_max_str_digits
        raise PayloadError(f"{what} is not valid JSON: {exc}") from None
    except RecursionError:  # cannot happen within max_depth; kept so nothing else escapes
        raise PayloadError(f"{what} is nested too deeply") from None
    if not isinstance(obj, dict):
        raise PayloadError(f"{what} must be a JSON object, got {type(obj).__name__}")
    return obj


def parse_args(payload: bytes | None) -> dict:
    """Decode a command payload: empty means {}, else a JSON object within the command limits."""
    return loads_object(payload, max_bytes=MAX_COMMAND_BYTES, max_depth=MAX_COMMAND_DEPTH)


def payload_size(payload: zenoh.ZBytes | None) -> int:
    """The size of a Zenoh payload without copying it into Python."""
    return 0 if payload is None else len(payload)


# -- who sent a command, and until when it is wanted ---------------------------------------


@dataclass(frozen=True)
class CommandMeta:
    """A command's attachment: the client's own name for itself and its deadline.

    `who` is what the client says (user@host pid N); it is not authenticated, the transport is
    (socket permissions, TLS, credentials). `sent` is the client's wall clock, `timeout_s` how
    long it waits for the reply.
    """

    who: str = "unknown client"
    sent: float | None = None
    timeout_s: float | None = None

    @classmethod
    def here(cls, timeout_s: float) -> CommandMeta:
        """Meta for a command sent from this process now."""
        try:
            user = os.getlogin()
        except OSError:
            try:
                user = pwd.getpwuid(os.geteuid()).pw_name
            except KeyError:
                user = f"uid {os.geteuid()}"
        return cls(f"{user}@{socket.gethostname()} pid {os.getpid()}", time.time(), timeout_s)

    def encode(self) -> bytes:
        """The attachment bytes."""
        return json.dumps(
            {"who": self.who, "sent": self.sent, "timeout_s": self.timeout_s}
        ).encode()

    @classmethod
    def decode(cls, data: bytes | None) -> CommandMeta:
        """Read an attachment; anything unreadable is an anonymous command without a deadline."""
        try:
            d = loads_object(data, max_bytes=1024, max_depth=1, what="attachment")
        except PayloadError:
            return cls()
        who, sent, timeout = d.get("who"), d.get("sent"), d.get("timeout_s")

        def num(v: object) -> float | None:
            ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            return float(v) if ok else None

        timeout = num(timeout)
        return cls(
            who[:200] if isinstance(who, str) and who else "unknown client",
            num(sent),
            timeout if timeout is not None and timeout > 0 else None,
        )

    def remaining(self, now: float) -> float | None:
        """Seconds left at wall time `now` (negative: expired in transit); None: no deadline."""
        if self.timeout_s is None:
            return None
        if self.sent is None or self.sent > now:  # no clock, or the client's runs ahead
            return self.timeout_s
        return self.timeout_s - (now - self.sent)


@dataclass(frozen=True)
class Request:
    """The command being served, for handlers that care: its meta and its loop-time deadline."""

    name: str
    meta: CommandMeta
    deadline: float


REQUEST: ContextVar[Request | None] = ContextVar("pointd_request", default=None)
"""Set by the bus while a command handler runs (time.monotonic() deadline, client meta)."""


# -- signed samples ----------------------------------------------------------------------

_SIG = struct.Struct(">4sQ64s")
_MAGIC = b"pd1\x00"


class Signer:
    """The daemon's per-run Ed25519 key: signs each sample it publishes, numbered."""

    def __init__(self) -> None:
        self._key = Ed25519PrivateKey.generate()
        self.public_hex = self._key.public_key().public_bytes_raw().hex()
        self._seq = 0

    def attachment(self, key_expr: str, payload: bytes) -> bytes:
        """The attachment for one sample: magic, sequence number, signature."""
        self._seq += 1
        sig = self._key.sign(_signed(key_expr, self._seq, payload))
        return _SIG.pack(_MAGIC, self._seq, sig)


def _signed(key_expr: str, seq: int, payload: bytes) -> bytes:
    return key_expr.encode() + b"\x00" + struct.pack(">Q", seq) + payload


class Verifier:
    """Checks samples against one daemon's public key; counts what it drops and why."""

    def __init__(self, public_hex: str) -> None:
        self._key = Ed25519PublicKey.from_public_bytes(bytes.fromhex(public_hex))
        self.public_hex = public_hex
        self._last: dict[str, int] = {}
        self.dropped: dict[str, int] = {}

    def _drop(self, why: str) -> bool:
        self.dropped[why] = self.dropped.get(why, 0) + 1
        return False

    def verify(self, key_expr: str, payload: bytes, attachment: bytes | None) -> bool:
        """True for a sample the daemon signed and that is newer than the last one on its key."""
        if attachment is None or len(attachment) != _SIG.size:
            return self._drop("unsigned")
        magic, seq, sig = _SIG.unpack(attachment)
        if magic != _MAGIC:
            return self._drop("unsigned")
        try:
            self._key.verify(sig, _signed(key_expr, seq, payload))
        except InvalidSignature:
            return self._drop("bad signature")
        if seq <= self._last.get(key_expr, 0):
            return self._drop("replayed")
        self._last[key_expr] = seq
        return True
