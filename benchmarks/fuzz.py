"""Fuzz every parser that reads bytes or text from outside, with a larger budget than CI.

The harnesses live next to their tests (tests/test_fuzz_*.py): each is a function
``fuzz_<parser>(n, seed) -> dict`` that feeds `n` generated inputs (structure-aware
mutations of valid frames mixed with random bytes) and asserts the parser's
invariants as it goes. This module holds the shared input generator (`Mutator`)
and a CLI that runs every harness with a budget and writes ``results/fuzz.json``:

    python -m benchmarks.fuzz --budget 100000 --out results/fuzz.json
    python -m benchmarks.fuzz --atheris metawear --atheris-runs 200000

With ``--atheris NAME`` (needs ``pip install atheris``) the named parser is also run
under atheris' coverage-guided mutator for ``--atheris-runs`` inputs.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import logging
import random
import re
import struct
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

log = logging.getLogger(__name__)

#: Byte values that tend to hit edge cases (sign bits, terminators, all ones).
INTERESTING_BYTES = (0x00, 0x01, 0x7F, 0x80, 0xFE, 0xFF)
#: 32-bit float patterns a wire field may carry: NaN, +-inf, huge, tiny, negative zero.
INTERESTING_FLOATS = tuple(
    struct.pack("<f", v) for v in (float("nan"), float("inf"), float("-inf"), 3.4e38, 1e-38, -0.0)
)


class Mutator:
    """Deterministic input generator: mutations of valid frames mixed with random bytes.

    `seeds` are valid inputs of the parser under test; every `generate()` returns
    either random bytes or one seed changed by a few structure-aware mutations
    (bit flips, truncation, extension, interesting bytes and floats at aligned
    offsets, splices of two seeds, duplicated or deleted slices).
    """

    def __init__(self, seeds: Sequence[bytes], seed: int = 0, max_random: int = 64) -> None:
        if not seeds:
            raise ValueError("seeds: need at least one valid input")
        self.seeds = [bytes(s) for s in seeds]
        self.rng = random.Random(seed)
        self.max_random = max_random

    def random_bytes(self) -> bytes:
        """Uniformly random bytes of random length (0..max_random)."""
        return self.rng.randbytes(self.rng.randint(0, self.max_random))

    def mutate(self, data: bytes) -> bytes:
        """One to three random mutations of `data`."""
        buf = bytearray(data)
        rng = self.rng
        for _ in range(rng.randint(1, 3)):
            op = rng.randrange(8)
            if op == 0 and buf:  # bit flip
                i = rng.randrange(len(buf))
                buf[i] ^= 1 << rng.randrange(8)
            elif op == 1 and buf:  # truncate
                del buf[rng.randrange(len(buf)) :]
            elif op == 2:  # extend with random tail
                buf += rng.randbytes(rng.randint(1, 8))
            elif op == 3 and buf:  # interesting byte
                buf[rng.randrange(len(buf))] = rng.choice(INTERESTING_BYTES)
            elif op == 4 and len(buf) >= 4:  # interesting float at an offset
                i = rng.randrange(len(buf) - 3)
                buf[i : i + 4] = rng.choice(INTERESTING_FLOATS)
            elif op == 5:  # splice with another seed
                other = rng.choice(self.seeds)
                cut = rng.randint(0, len(buf))
                buf = buf[:cut] + other[rng.randint(0, len(other)) :]
            elif op == 6 and buf:  # duplicate a slice
                i = rng.randrange(len(buf))
                j = rng.randint(i, len(buf))
                buf[i:i] = buf[i:j]
            elif buf:  # delete a slice
                i = rng.randrange(len(buf))
                del buf[i : rng.randint(i, len(buf))]
        return bytes(buf)

    def generate(self) -> bytes:
        """The next input: 1 in 4 random bytes, else a mutated seed."""
        if self.rng.random() < 0.25:
            return self.random_bytes()
        return self.mutate(self.rng.choice(self.seeds))


@contextlib.contextmanager
def quiet(*names: str) -> Iterator[None]:
    """Silence the named loggers while fuzzing (garbage makes a lot of warnings and tracebacks)."""
    loggers = [logging.getLogger(n) for n in names]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        for lg, level in zip(loggers, levels, strict=True):
            lg.setLevel(level)


# -- CLI ------------------------------------------------------------------------------------

#: parser name -> (module, harness function); each harness is `fn(n, seed) -> dict`.
HARNESSES: dict[str, tuple[str, str]] = {
    "metawear": ("tests.test_fuzz_ble", "fuzz_metawear"),
    "myo": ("tests.test_fuzz_ble", "fuzz_myo"),
    "crtp": ("tests.test_fuzz_radio", "fuzz_crtp"),
    "mavlink": ("tests.test_fuzz_radio", "fuzz_mavlink"),
    "mavlink_signed": ("tests.test_fuzz_radio", "fuzz_mavlink_signed"),
    "arsdk": ("tests.test_fuzz_radio", "fuzz_arsdk"),
    "config_toml": ("tests.test_fuzz_config", "fuzz_config_toml"),
    "config_tables": ("tests.test_fuzz_config", "fuzz_config_tables"),
    "command_payloads": ("tests.test_fuzz_commands", "fuzz_command_payloads"),
    "state_payloads": ("tests.test_fuzz_commands", "fuzz_state_payloads"),
    "engine_commands": ("tests.test_fuzz_commands", "fuzz_engine_commands"),
    "safety_sessions": ("tests.test_safety_invariants", "run_sessions"),
}

#: parser name -> (module, function returning a one-input callable for atheris).
ATHERIS_TARGETS: dict[str, tuple[str, str]] = {
    "metawear": ("tests.test_fuzz_ble", "metawear_target"),
    "myo": ("tests.test_fuzz_ble", "myo_target"),
    "mavlink": ("tests.test_fuzz_radio", "mavlink_target"),
    "arsdk": ("tests.test_fuzz_radio", "arsdk_target"),
    "command_payloads": ("tests.test_fuzz_commands", "payload_target"),
}


def _load(spec: tuple[str, str]) -> Callable:
    module, name = spec
    return getattr(importlib.import_module(module), name)


def run_atheris(name: str, runs: int, artifacts: Path) -> dict:
    """Run one parser under atheris for `runs` inputs in a child process (libFuzzer exits
    the process when done); returns its counts and any crashing input (base64), or why it
    could not run. Crashing inputs are written into `artifacts`."""
    try:
        import atheris  # noqa: F401
    except ImportError:
        return {"skipped": "atheris is not installed (pip install atheris)"}
    artifacts.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "benchmarks.fuzz", "--atheris-child", name]
    cmd += ["--atheris-runs", str(runs), "--out", str(artifacts / "unused.json")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=3600)
    out: dict = {k: int(v) for k, v in re.findall(r"stat::(\w+):\s*(\d+)", proc.stderr)}
    out.update(returncode=proc.returncode, wall_s=round(time.perf_counter() - t0, 2))
    if proc.returncode != 0:
        text = proc.stdout + proc.stderr
        crash = re.search(r"Base64: (\S+)", text)
        error = re.search(r"Uncaught Python exception: ===\n(.*)", text)
        out["crash_base64"] = crash.group(1) if crash else None
        out["crash_error"] = error.group(1) if error else None
    return out


def _atheris_child(name: str, runs: int, artifacts: Path) -> None:
    """The child side of `run_atheris`: instrument the project, fuzz one target."""
    import atheris

    with atheris.instrument_imports(include=["drivers", "pointd"]):
        target = _load(ATHERIS_TARGETS[name])()
    argv = [sys.argv[0], f"-runs={runs}", "-print_final_stats=1"]
    atheris.Setup([*argv, f"-artifact_prefix={artifacts}/atheris-{name}-"], target)
    atheris.Fuzz()


def main(argv: Sequence[str] | None = None) -> int:
    """Run the harnesses and write the counts as JSON."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--budget", type=int, default=100_000, help="inputs per parser")
    ap.add_argument("--sessions", type=int, default=1000, help="randomized safety sessions")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--only", action="append", choices=sorted(HARNESSES), help="run just these")
    ap.add_argument("--atheris", action="append", choices=sorted(ATHERIS_TARGETS), default=[])
    ap.add_argument("--atheris-runs", type=int, default=100_000)
    ap.add_argument("--atheris-child", choices=sorted(ATHERIS_TARGETS), help=argparse.SUPPRESS)
    ap.add_argument("--out", default="results/fuzz.json")
    args = ap.parse_args(argv)
    if args.atheris_child:
        _atheris_child(args.atheris_child, args.atheris_runs, Path(args.out).parent)
        return 0
    logging.basicConfig(level=logging.WARNING)
    logging.getLogger("pointd").setLevel(logging.ERROR)
    logging.getLogger("drivers").setLevel(logging.ERROR)
    results: dict[str, dict] = {}
    failed = False
    for name in args.only or list(HARNESSES):
        n = args.sessions if name == "safety_sessions" else args.budget
        t0 = time.perf_counter()
        try:
            counts = _load(HARNESSES[name])(n, args.seed)
            counts["ok"] = True
        except Exception as exc:  # an invariant or a contract broke: record it, go on
            counts = {"ok": False, "failure": f"{type(exc).__name__}: {exc}"[:2000]}
            failed = True
        counts["wall_s"] = round(time.perf_counter() - t0, 2)
        results[name] = counts
        print(f"{name:18s} {json.dumps(counts, sort_keys=True)}", flush=True)
    for name in args.atheris:
        results[f"atheris_{name}"] = run_atheris(name, args.atheris_runs, Path(args.out).parent)
        print(f"atheris {name}: {results[f'atheris_{name}']}", flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps({"budget": args.budget, "seed": args.seed, "results": results}, indent=2)
    )
    print(f"wrote {out}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
