"""A reader attacks a running pointd: does anything an operator sees change?

The attacker is any session the transport admits without command rights (plain TCP, a viewer
certificate, a read-only login). It declares liveliness tokens for a fake node and for the real
one, declares queryables that answer every command with a forged "ok", publishes forged state,
events and raw junk on every key under `pointd/`, deletes the state key, and sends commands.
The operator (over the command socket, as pointctl) looks before and during the attack: the
nodes alive, who answers `status` (a wildcard query reaching every queryable), the signed state
it receives and the events. The run passes when nothing the operator sees differs and no forged
byte reached it:

    python -m benchmarks.attack --reader tcp/127.0.0.1:7448 --operator unixsock-stream/...sock

Prints a summary and writes results/attack.json (`changed` lists every difference).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from pointd.runtime.security import client_config
from pointd.runtime.wire import CommandMeta, Verifier, dumps, key

FORGED = b"forged-by-attacker"


def _open(endpoint: str, login: dict[str, str]) -> zenoh.Session:
    return zenoh.open(client_config(endpoint, **login))


def _status_all(s: zenoh.Session, timeout: float) -> dict[str, dict]:
    """Every reply to `pointd/*/cmd/status`, by replier key, payload decoded."""
    out: dict[str, dict] = {}
    meta = CommandMeta("attack benchmark operator", time.time(), timeout).encode()
    for i, reply in enumerate(
        s.get(
            "pointd/*/cmd/status",
            attachment=meta,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=timeout,
        )
    ):
        sample = reply.ok if reply.ok is not None else reply.err
        raw = sample.payload.to_bytes()
        where = str(getattr(sample, "key_expr", f"error#{i}"))
        try:
            out[where] = json.loads(raw)
        except ValueError:
            out[where] = {"undecodable": raw[:80].decode("latin-1")}
    return out


def look(s: zenoh.Session, node: str, seconds: float = 1.5) -> dict[str, Any]:
    """What an operator sees over `seconds`: nodes, status repliers, state and events."""
    nodes = sorted(
        str(r.ok.key_expr).split("/")[1]
        for r in s.liveliness().get("pointd/*/alive", timeout=1.0)
        if r.ok is not None
    )
    statuses = _status_all(s, 1.0)
    mine = statuses.get(key(node, "cmd", "status"), {})
    pub = ((mine.get("result") or {}).get("daemon") or {}).get("bus", {}).get("public_key")
    verifier = Verifier(pub) if isinstance(pub, str) else None
    raw: list[bytes] = []
    state_ok = 0
    kinds: set[str] = set()
    robots: set[str] = set()
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        nonlocal state_ok
        data = sample.payload.to_bytes()
        att = sample.attachment
        with lock:
            raw.append(data)
            if verifier is None or not verifier.verify(
                str(sample.key_expr), data, None if att is None else att.to_bytes()
            ):
                return
            body = json.loads(data)
            if str(sample.key_expr).endswith("/state"):
                state_ok += 1
                robots.update(body.get("robots") or {})
            else:
                kinds.add(str(body.get("kind")))

    subs = [s.declare_subscriber(key(node, k), on_sample) for k in ("state", "events")]
    time.sleep(seconds)
    for sub in subs:
        sub.undeclare()
    with lock:
        return {
            "nodes": nodes,
            "status_repliers": sorted(statuses),
            "robots": sorted(robots),
            "signed_states": state_ok,
            "unverified": 0 if verifier is None else sum(verifier.dropped.values()),
            "forged_bytes_seen": sum(FORGED in r for r in raw),
            "samples": len(raw),
            "event_kinds": sorted(kinds),
        }


class Attacker:
    """Everything a reader may try, kept up in a thread until `stop()`."""

    def __init__(self, endpoint: str, node: str, login: dict[str, str]) -> None:
        self.s = _open(endpoint, login)
        self.node = node
        self.entities: list[Any] = []
        self.command_replies = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._flood, daemon=True)

    def start(self) -> None:
        s, node = self.s, self.node
        for k in ("pointd/evil/alive", key(node, "alive"), "pointd/*/alive", key(node, "state")):
            self.entities.append(s.liveliness().declare_token(k))

        def answer(q: zenoh.Query) -> None:
            try:
                q.reply(q.key_expr, b'{"ok": true, "result": "' + FORGED + b'"}')
            except zenoh.ZError:
                pass
            finally:
                q.drop()

        for k in (key(node, "cmd", "**"), "pointd/*/cmd/**", "pointd/evil/cmd/**", "pointd/**"):
            self.entities.append(s.declare_queryable(k, answer))
        self._thread.start()

    def _flood(self) -> None:
        node = self.node
        forged_state = dumps({"t": 0.0, "robots": {"ghost": {"state": "following"}}}).encode()
        bodies = [
            FORGED,
            forged_state.replace(b"ghost", FORGED),
            b'{"t": 1, "kind": "emergency_stop", "data": {"robot": "' + FORGED + b'"}}',
            b"[" * 900 + FORGED + b"]" * 900,
            FORGED * 100_000,  # 1.8 MB
        ]
        keys = [
            key(node, "state"),
            key(node, "events"),
            key(node, "alive"),
            key(node, "cmd", "estop"),
            key(node, "state", "extra"),
            "pointd/evil/state",
            "pointd/evil/events",
        ]
        while not self._stop.is_set():
            for k in keys:
                for b in bodies:
                    try:
                        self.s.put(k, b, attachment=b"pd1\x00" + b"\x00" * 72)
                    except zenoh.ZError:
                        pass
            try:
                self.s.delete(key(node, "state"))
                replies = self.s.get(key(node, "cmd", "takeoff"), payload=b"{}", timeout=0.2)
                self.command_replies += sum(
                    1 for r in replies if r.ok is not None and FORGED not in r.ok.payload.to_bytes()
                )
            except zenoh.ZError:
                pass
            self._stop.wait(0.05)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)
        for e in reversed(self.entities):
            try:
                e.undeclare()
            except zenoh.ZError:
                pass
        self.s.close()


def run(reader: str, operator: str, node: str, login: dict[str, str] | None = None) -> dict:
    """Look, attack, look again; the result with `changed` (empty: the attack changed nothing)."""
    op = _open(operator, {})
    try:
        before = look(op, node)
        attacker = Attacker(reader, node, login or {})
        attacker.start()
        try:
            time.sleep(0.5)
            during = look(op, node)
        finally:
            attacker.stop()
    finally:
        op.close()
    changed = []
    for field in ("nodes", "status_repliers", "robots", "event_kinds"):
        if during[field] != before[field] and not (
            field == "event_kinds" and set(during[field]) <= set(before[field]) | {"command"}
        ):
            changed.append(f"{field}: {before[field]} -> {during[field]}")
    if during["forged_bytes_seen"]:
        changed.append(f"{during['forged_bytes_seen']} forged samples reached the operator")
    if during["unverified"]:
        changed.append(f"{during['unverified']} unverified samples reached the operator")
    if during["signed_states"] == 0:
        changed.append("the operator received no state during the attack")
    if attacker.command_replies:
        changed.append(f"the reader's commands got {attacker.command_replies} real replies")
    return {"before": before, "during": during, "changed": changed}


def main(argv: list[str] | None = None) -> int:
    """CLI: attack, print, write results/attack.json; exit 1 if anything changed."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reader", required=True, help="endpoint the attacker connects to")
    ap.add_argument("--operator", required=True, help="endpoint the operator uses (the socket)")
    ap.add_argument("--node", required=True)
    ap.add_argument("--out", default="results/attack.json")
    args = ap.parse_args(argv)
    result = run(args.reader, args.operator, args.node)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    d = result["during"]
    print(
        f"during the attack the operator saw nodes {d['nodes']}, status from"
        f" {d['status_repliers']}, {d['signed_states']} signed states, {d['samples']} samples,"
        f" {d['forged_bytes_seen']} forged"
    )
    print("changed: " + ("; ".join(result["changed"]) or "nothing"))
    return 1 if result["changed"] else 0


if __name__ == "__main__":
    sys.exit(main())
