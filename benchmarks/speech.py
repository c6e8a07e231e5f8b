"""Utterance-to-action latency of spoken/written commands (thesis 5.1.1: the cloud services
took up to 1.5 s, which "significantly affected the user experience").

The real Supervisor with the simulated devices of config/sim.toml and the Zenoh bus on
loopback; a client sends `cmd/say` {"text": "You!"} as `pointctl say` does and we time, on one
monotonic clock, from the query leaving the client to (a) the reply arriving and (b) the
selected robot's driver being asked to light its LED (the command's action). The text part
only: a recognizer's own time (Vosk on the field laptop) comes on top.

Usage: python -m benchmarks.speech [--n 200] [--quick] [--out results/speech.json]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import platform
import time
from pathlib import Path

import numpy as np
import zenoh

from pointd.cli.pointctl import call
from pointd.runtime.bus import Bus
from pointd.runtime.config import parse_config
from pointd.runtime.daemon import Supervisor
from pointd.runtime.sdnotify import Notifier
from pointd.runtime.wire import zenoh_config
from tests.test_bus import free_port

REPO = Path(__file__).resolve().parents[1]


def _config(endpoint: str):
    import tomllib

    data = tomllib.loads((REPO / "config" / "sim.toml").read_text())
    data["node"] = "speechbench"
    data["bus"] = {"listen": [endpoint], "security": {"enabled": False}}
    data["users"][0]["imu"]["target"] = [2.0, 0.5, 1.0]  # where sim1 hovers
    return parse_config(data)


async def _run(n: int) -> dict:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = _config(endpoint)
    sup = Supervisor(cfg, observers=[Bus.from_config(cfg)], notifier=Notifier(None))
    lit: list[float] = []
    dev = sup.robots["sim1"]
    orig = dev.set_led

    async def set_led(led):
        if led.rgb == (160, 0, 255):
            lit.append(time.monotonic())
        await orig(led)

    dev.set_led = set_led
    stop = asyncio.Event()
    task = asyncio.create_task(sup.run(stop))
    loop = asyncio.get_running_loop()
    while not sup.running:
        await asyncio.sleep(0.05)
    sup.command("takeoff", {"robot": "sim1"})
    while sup.engine.snapshot(sup.clock())["robots"]["sim1"]["state"] != "autonomous":
        await asyncio.sleep(0.05)
    await asyncio.sleep(1.5)  # the simulated arm settles on the robot
    s = zenoh.open(zenoh_config("client", connect=[endpoint]))
    replies, actions, refused = [], [], 0
    try:
        for _ in range(n):
            before = len(lit)
            t0 = time.monotonic()
            reply = await loop.run_in_executor(None, call, s, "speechbench", "say", {"text": "You!"}, 5.0)
            replies.append(time.monotonic() - t0)
            if not reply.get("ok"):
                refused += 1
                continue
            deadline = time.monotonic() + 2.0
            while len(lit) == before and time.monotonic() < deadline:
                await asyncio.sleep(0.001)
            if len(lit) > before:
                actions.append(lit[before] - t0)
            await asyncio.sleep(0.05)
    finally:
        s.close()
        stop.set()
        await task

    def stats(xs: list[float]) -> dict:
        a = np.asarray(xs) * 1000.0
        if not len(a):
            return {"n": 0}
        return {"n": int(len(a)), "median_ms": float(np.median(a)),
                "p90_ms": float(np.percentile(a, 90)), "max_ms": float(a.max())}

    return {"reply": stats(replies), "action": stats(actions), "refused": refused, "sent": n}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--quick", action="store_true", help="30 utterances")
    ap.add_argument("--out", default="results/speech.json")
    a = ap.parse_args()
    n = 30 if a.quick else a.n
    res = asyncio.run(_run(n))
    res["machine"] = platform.machine()
    for k in ("reply", "action"):
        r = res[k]
        print(f"say -> {k:<6}: n={r['n']}  median {r.get('median_ms', float('nan')):.1f} ms  "
              f"p90 {r.get('p90_ms', float('nan')):.1f} ms  worst {r.get('max_ms', float('nan')):.1f} ms")
    print(f"refused: {res['refused']} of {res['sent']}")
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
