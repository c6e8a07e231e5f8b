"""Print each robot's position in {H} and every event: `python examples/subscriber.py [ENDPOINT]`."""

import sys
import time

from pointd.client import Client

with Client(sys.argv[1] if len(sys.argv) > 1 else None) as client:
    client.on_event(lambda e: print(f"event {e.t:.2f} {e.kind} {e.data}", flush=True))
    client.on_state(lambda s: print(" ".join(f"{r.name}={r.position_h}" for r in s.robots.values()), flush=True))
    time.sleep(float(sys.argv[2]) if len(sys.argv) > 2 else 1e9)
