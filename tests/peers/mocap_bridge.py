"""A motion-capture bridge on loopback: a Zenoh peer that listens on a free TCP port, so a
`[robots.pose] source = "zenoh:KEY"` with `connect = [endpoint]` can subscribe to what it
publishes (the message: pointd/runtime/poses.py)."""

from __future__ import annotations

import contextlib
import json
import socket
from collections.abc import Iterator

import zenoh


@contextlib.contextmanager
def mocap_bridge() -> Iterator[tuple[zenoh.Session, str]]:
    """The bridge's session and its endpoint, closed after the block."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("listen/endpoints", json.dumps([endpoint]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(cfg)
    try:
        yield session, endpoint
    finally:
        with contextlib.suppress(Exception):
            session.close()
