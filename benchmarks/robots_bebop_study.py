"""`pointd sim study3d --config config/bebop.toml` against the fake Bebop flying family members.

The whole daemon (Supervisor, engine, simulated person) drives the Bebop driver over ARSDK3
on loopback while the peer process flies an airframe unlike the nominal one
(`tests.peers.bebop_peer.parse_airframe`). Reports per airframe the targets cleared, the
time and the relative path length (path / straight line) of each segment; writes
results/robots_bebop_study.json. Wall-clock paced: a few minutes per airframe.

    python -m benchmarks.robots_bebop_study [--airframes "0.45,0.15,5,0;0.3,0.3,5,0.2,0,2,0.4"]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from pointd.sim.runner import run_with_config
from tests.peers.bebop_peer import peer_process

REPO = Path(__file__).resolve().parents[1]
AIRFRAMES = (
    "0.6,0.12,5,0",  # the peer's nominal airframe
    "0.45,0.15,5,0",  # the airframe of the issue (3 of 4 targets in 113 s before)
    "0.3,0.3,5,0.2,0,2,0.4",  # slow tilt, late odometry, 2 m/s wind, sagging battery
)


def run(airframe: str, time_limit_s: float) -> dict:
    """study3d against one airframe; the runner's metrics, trimmed to what compares."""
    text = (REPO / "config" / "bebop.toml").read_text()
    with tempfile.TemporaryDirectory() as tmp, peer_process(airframe=airframe) as (port, _):
        config = Path(tmp) / "bebop.toml"
        config.write_text(text.replace("discovery_port = 44444", f"discovery_port = {port}"))
        res = run_with_config(
            "study3d", str(config), 0, lambda line: None, time_limit_s=time_limit_s
        )
    segments = [
        {
            k: s.get(k)
            for k in ("index", "time_to_target", "path_length", "straight", "relative_length")
        }
        for s in res.get("segments") or []
    ]
    return {
        "airframe": airframe,
        "completed": res.get("completed"),
        "targets_cleared": res.get("targets_cleared"),
        "targets_total": res.get("targets_total"),
        "sim_time_s": round(res.get("sim_time_s", 0.0), 1),
        "segments": segments,
        "failure": res.get("failure"),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--airframes", default=";".join(AIRFRAMES))
    ap.add_argument("--time-limit", type=float, default=240.0)
    ap.add_argument("--out", default=str(REPO / "results"))
    args = ap.parse_args()
    results = []
    for airframe in args.airframes.split(";"):
        r = run(airframe, args.time_limit)
        results.append(r)
        rel = [s["relative_length"] for s in r["segments"] if s["relative_length"] is not None]
        print(
            f"{airframe:28s} cleared {r['targets_cleared']}/{r['targets_total']} in "
            f"{r['sim_time_s']} s, relative path lengths {[round(x, 2) for x in rel]}",
            flush=True,
        )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "robots_bebop_study.json").write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
