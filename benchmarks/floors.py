"""Floors: install the lowest versions pyproject.toml allows into a fresh venv, then use them.

`uv pip install --resolution lowest-direct` picks each direct dependency at its floor unless
another requirement lifts it (cflib 0.1.32 asks numpy ~= 2.2, so numpy comes at 2.2, not at
pointd's own 1.26); the table printed says, per package, the floor and what was installed. In
that venv every module of pointd/ and drivers/ is imported, `pointd.runtime.versions.problems()`
must be empty, and the given test files run (by default those of the drivers, the bus, the
recorder and the live view, which talk to peers through bleak/bumble, cflib, pymavlink, zenoh,
cryptography, foxglove-sdk, mcap, websockets and click). The test extra resolves with the rest,
so a test-only package can lift a runtime one (amqtt lifts bumble through websockets): the
table says so.

Needs uv (`pip install 'pointd[floors]'`) and the package index; takes minutes, so it is not
part of the test suite.

Usage: python -m benchmarks.floors [--out results] [--keep DIR] [--tests tests/test_x.py ...]
Prints the table and the outcome; writes <out>/floors.json. Exit status 0 when all passed.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_TESTS = [
    "tests/test_versions.py",
    "tests/test_crazyflie.py",
    "tests/test_mavlink.py",
    "tests/test_ble_backend.py",
    "tests/test_metawear.py",
    "tests/test_myo.py",
    "tests/test_bus.py",
    "tests/test_security.py",
    "tests/test_recorder.py",
    "tests/test_live.py",
    "tests/test_pointctl.py",
]
_IMPORT_ALL = """
import importlib, json, pkgutil, sys
import pointd, drivers
from pointd.runtime import versions
failed = {}
for pkg in (pointd, drivers):
    for mod in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
        if mod.name == "pointd.__main__":
            continue
        try:
            importlib.import_module(mod.name)
        except Exception as exc:  # each failure is reported, the others still tried
            failed[mod.name] = f"{type(exc).__name__}: {exc}".splitlines()[0]
installed = {d: versions.installed(d) for d in versions.floors()}
print(json.dumps({"failed": failed, "problems": versions.problems(), "installed": installed}))
"""


def _run(cmd: list[str], **kw: object) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, **kw)  # type: ignore[call-overload]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results")
    ap.add_argument("--keep", help="make the venv here and keep it (default: a temporary one)")
    ap.add_argument("--tests", nargs="*", default=DEFAULT_TESTS)
    args = ap.parse_args(argv)
    uv = shutil.which("uv") or shutil.which("uv", path=str(Path(sys.executable).parent))
    if uv is None:
        print("floors: needs uv: pip install 'pointd[floors]'", file=sys.stderr)
        return 2
    tmp = None if args.keep else tempfile.TemporaryDirectory(prefix="pointd-floors-")
    venv = Path(args.keep or tmp.name) / "venv"  # type: ignore[union-attr]
    py = venv / "bin" / "python"
    t0 = time.monotonic()
    steps = [
        [uv, "venv", "-q", "--python", sys.executable, str(venv)],
        [uv, "pip", "install", "-q", "--python", str(py), "--resolution", "lowest-direct",
         "-e", f"{ROOT}[test]"],
    ]  # fmt: skip
    for cmd in steps:
        res = _run(cmd)
        if res.returncode != 0:
            print(f"floors: {' '.join(cmd[:3])} failed: {res.stderr.strip()}", file=sys.stderr)
            return 1
    install_s = time.monotonic() - t0
    res = _run([str(py), "-c", _IMPORT_ALL])
    if res.returncode != 0:
        print(f"floors: the import check failed: {res.stderr.strip()}", file=sys.stderr)
        return 1
    report = json.loads(res.stdout)
    floors = json.loads(_run([str(py), "-c", (
        "import json; from pointd.runtime import versions; "
        "print(json.dumps({d: str(v) for d, v in versions.floors().items()}))"
    )]).stdout)  # fmt: skip
    print(f"{'package':24} {'floor':>10} {'installed':>12}")
    for dist, floor in sorted(floors.items()):
        got = report["installed"].get(dist) or "-"
        lifted = "" if got == "-" or Version(got) == Version(floor) else "  (above the floor)"
        print(f"{dist:24} {floor:>10} {got:>12}{lifted}")
    for name, why in report["failed"].items():
        print(f"import failed: {name}: {why}")
    for line in report["problems"]:
        print(f"refused: {line}")
    t1 = time.monotonic()
    tests = _run([str(py), "-m", "pytest", "-q", "-rfE", "--tb=line", "-p", "no:cacheprovider", *args.tests])
    tail = tests.stdout.strip().splitlines()[-1:] or [tests.stderr.strip()]
    print(f"tests ({len(args.tests)} files): {tail[0]}")
    if tests.returncode != 0:
        print("\n".join(ln for ln in tests.stdout.splitlines() if ln.startswith(("FAILED", "ERROR"))))
    ok = not report["failed"] and not report["problems"] and tests.returncode == 0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "floors.json").write_text(json.dumps({
        "ok": ok, "floors": floors, "installed": report["installed"],
        "import_failed": report["failed"], "refused": report["problems"],
        "tests": args.tests, "tests_summary": tail[0], "tests_returncode": tests.returncode,
        "install_s": round(install_s, 1), "tests_s": round(time.monotonic() - t1, 1),
    }, indent=2) + "\n")  # fmt: skip
    print(f"floors: {'ok' if ok else 'FAILED'} (install {install_s:.0f} s); wrote {out / 'floors.json'}")
    if tmp is not None:
        tmp.cleanup()
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
