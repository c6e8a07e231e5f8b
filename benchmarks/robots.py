"""All robot drivers over loopback, side by side: setpoint rate delivered, pose age, driver CPU.

Runs each per-kind benchmark (benchmarks/robots_<kind>.py) in its own process, one after
the other so they do not compete for the two cores, then prints one table and writes
results/robots.json with every kind's full result. `bebop_family` is the Bebop position
controller across the airframe family (benchmarks/robots_bebop_family.py: per member step
overshoot, 5 cm settling time and circle error; worst member next to the median).

    python -m benchmarks.robots [--seconds 60 | --quick] [--kinds crazyflie,mavlink,bebop,bebop_family]
    python -m benchmarks.robots --scale [--seconds 20] [--n 1,5,10,30]

`--scale` runs benchmarks/robots_scale.py instead: N drivers of each kind (and N MetaWear
wearables through bleak + bumble) against N loopback peers, CPU per device for each N.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
KINDS = ("crazyflie", "mavlink", "bebop", "bebop_family")


def run_kind(kind: str, seconds: float, workdir: Path) -> dict:
    """Run one kind's benchmark and return its JSON result."""
    out = workdir / kind
    out.mkdir()
    # The crazyflie benchmark takes a file path; the others take a folder.
    target = out / "robots_crazyflie.json" if kind == "crazyflie" else out
    cmd = [sys.executable, "-m", f"benchmarks.robots_{kind}", "--seconds", str(seconds),
           "--out", str(target)]
    if kind == "bebop_family" and seconds <= 10.0:
        cmd.append("--quick")
    print(f"[{kind}] running {seconds:.0f} s ...", flush=True)
    subprocess.run(cmd, cwd=REPO, check=True, stdout=subprocess.DEVNULL)
    return json.loads((out / f"robots_{kind}.json").read_text())


def _get(d: dict, *keys: str) -> object:
    for k in keys:
        if k in d:
            return d[k]
    return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--quick", action="store_true", help="10 s per kind")
    ap.add_argument("--kinds", default=",".join(KINDS))
    ap.add_argument("--out", type=Path, default=REPO / "results" / "robots.json")
    ap.add_argument("--scale", action="store_true", help="CPU per device for N = 1, 5, 10, 30")
    ap.add_argument("--n", default="1,5,10,30", help="with --scale: the fleet sizes")
    args = ap.parse_args()
    if args.scale:
        from benchmarks import robots_scale

        kinds = args.kinds if args.kinds != ",".join(KINDS) else ",".join(robots_scale.KINDS)
        out = args.out if args.out != REPO / "results" / "robots.json" else None
        sys.argv = [sys.argv[0], "--seconds", str(10.0 if args.quick else min(args.seconds, 20.0)),
                    "--kinds", kinds, "--n", args.n, *(["--out", str(out)] if out else [])]  # fmt: skip
        robots_scale.main()
        return
    seconds = 10.0 if args.quick else args.seconds
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for kind in args.kinds.split(","):
            results[kind] = run_kind(kind, seconds, Path(tmp))
    print(f"\n{'kind':<10} {'setpoint Hz delivered':>22} {'pose age':>28} {'driver CPU %':>13}")
    for kind, r in results.items():
        if kind == "bebop_family":
            continue
        rate = _get(r, "setpoint_rate_delivered_hz", "setpoint_rate_at_peer_hz")
        age = _get(r, "pose_age_ms")
        cpu = _get(r, "driver_cpu_pct", "driver_cpu_pct_of_one_core")
        age_txt = f"p50 {age.get('median')} / p99 {age.get('p99')} ms" if age else "-"
        print(f"{kind:<10} {rate!s:>22} {age_txt:>28} {cpu!s:>13}")
    family = results.get("bebop_family")
    if family:
        print(f"\nbebop position controller over {family['members']} airframes "
              f"({family['target']}):")
        for name in ("controller", "baseline_pd"):
            s = family[name]["summary"]
            print(f"  {name:12s} meet {family[name]['meeting_target']:>3}/{family['members']}"
                  f"  overshoot % median {s['overshoot_pct']['median']:.1f} worst "
                  f"{s['overshoot_pct']['worst']:.1f}  settle s median {s['settle_s']['median']:.2f}"
                  f" worst {s['settle_s']['worst']:.2f}  circle rms m median "
                  f"{s['circle_rms_m']['median']:.3f} worst {s['circle_rms_m']['worst']:.3f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"seconds": seconds, "kinds": results}, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
