"""Fuzz the TOML config loader (issue 6, "Bad input").

Two harnesses of 10,000 inputs each, seeded from the example files in config/:

* `fuzz_config_tables`: structure-aware mutations of the parsed tables (a leaf
  replaced by a value of another type or an edge value such as NaN, a key
  deleted, an unknown key added, an array lengthened or emptied) go to
  `parse_config`;
* `fuzz_config_toml`: byte-level mutations of the TOML files go to `load_config`
  (every 10th, as a file) or, kept valid UTF-8, to tomllib + `parse_config`.

The loader's contract: a `Config` or a `ConfigError` whose message names the
key path, nothing else. An accepted config must also be safe to fly with (a
real geofence box, finite positive limits), must build an `Engine`, and its
devices must build or fail with `ConfigError` (`build_devices`, no I/O).
"""

from __future__ import annotations

import copy
import math
import random
import tomllib
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from benchmarks.fuzz import Mutator
from pointd.core.engine import Engine
from pointd.runtime.config import Config, ConfigError, build_devices, load_config, parse_config

N_INPUTS = 10_000
N_EXAMPLES = 1_000
CONFIG_DIR = Path(__file__).resolve().parent.parent / "config"

pytestmark = pytest.mark.timeout(90)

EDGE_VALUES: tuple[Any, ...] = (
    None,  # stands for "delete the key"
    "",
    "x",
    "../../etc",
    "bumble:",
    0,
    -1,
    1,
    2**63 - 1,
    -(2**63),
    0.0,
    -0.0,
    1e-12,
    1e308,
    math.nan,
    math.inf,
    -math.inf,
    True,
    False,
    [],
    [0.0],
    [1.0, 2.0, 3.0],
    [math.nan, 0.0, 0.0],
    [[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]],
    {},
    {"unknown": 1},
)


def example_files() -> list[Path]:
    """The annotated example configs every mutation starts from."""
    files = sorted(CONFIG_DIR.glob("*.toml"))
    assert files, f"no example configs in {CONFIG_DIR}"
    return files


def _leaves(node: Any, path: tuple = ()) -> list[tuple]:
    """Paths (tuples of keys / indices) of every value in a parsed TOML document."""
    out = [path] if path else []
    if isinstance(node, dict):
        for k, v in node.items():
            out += _leaves(v, (*path, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _leaves(v, (*path, i))
    return out


def _parent(doc: Any, path: tuple) -> Any:
    for k in path[:-1]:
        doc = doc[k]
    return doc


def mutate_table(rng: random.Random, doc: dict) -> dict:
    """One to three structure-aware mutations of a parsed config (a deep copy)."""
    doc = copy.deepcopy(doc)
    for _ in range(rng.randint(1, 3)):
        paths = _leaves(doc)
        if not paths:
            break
        path = rng.choice(paths)
        parent, last = _parent(doc, path), path[-1]
        value = rng.choice(EDGE_VALUES)
        op = rng.randrange(4)
        if op == 0 and isinstance(parent, dict):  # unknown key next to a known one
            parent[f"{last}_x" if isinstance(last, str) else "zz"] = value
        elif op == 1 and isinstance(parent[last], list):  # lengthen or empty an array
            parent[last] = parent[last] * 2 if rng.random() < 0.5 else []
        elif value is None:
            del parent[last]
        else:
            parent[last] = copy.deepcopy(value)
    return doc


def check_error(exc: ConfigError) -> None:
    """A refusal names where: `path: reason` with a non-empty path and reason."""
    path, sep, reason = str(exc).partition(": ")
    assert sep and path.strip() and reason.strip(), f"ConfigError without a key path: {exc}"


def check_accepted(cfg: Config) -> None:
    """An accepted config is safe to fly with and builds an engine; devices build or refuse."""
    s = cfg.engine.safety
    lo, hi = s.geofence_min, s.geofence_max
    assert all(math.isfinite(v) for v in (*lo, *hi)), s
    assert all(a < b for a, b in zip(lo, hi, strict=True)), f"empty geofence accepted: {s}"
    assert math.isfinite(s.keep_out_radius) and s.keep_out_radius >= 0, s
    assert math.isfinite(s.max_speed) and s.max_speed > 0, s
    assert math.isfinite(s.stale_timeout_s) and s.stale_timeout_s > 0, s
    assert math.isfinite(cfg.tick_hz) and cfg.tick_hz > 0
    Engine(cfg.engine)
    try:
        build_devices(cfg)
    except ConfigError as exc:
        check_error(exc)


#: First reproduction of an accepted config the engine or a driver then refuses.
UNUSABLE: dict[str, str] = {}


def _outcome(parse: Any) -> str:
    """ "accepted", "refused", or "unusable": accepted, but Engine() or a driver raised."""
    try:
        cfg = parse()
    except ConfigError as exc:
        check_error(exc)
        return "refused"
    try:
        check_accepted(cfg)
    except (ValueError, TypeError, KeyError) as exc:  # not ConfigError: a loader bug
        UNUSABLE.setdefault("first", f"{type(exc).__name__}: {exc} in {dict(cfg.raw)!r}"[:800])
        return "unusable"
    return "accepted"


def fuzz_config_tables(n: int, seed: int) -> dict:
    """`n` mutated tables through parse_config; only Config or ConfigError may come out."""
    rng = random.Random(seed)
    docs = [tomllib.loads(f.read_text()) for f in example_files()]
    counts = {"fed": 0, "accepted": 0, "refused": 0, "unusable": 0}
    for _ in range(n):
        doc = mutate_table(rng, rng.choice(docs))
        counts[_outcome(lambda doc=doc: parse_config(doc, source="fuzz"))] += 1
        counts["fed"] += 1
    if counts["unusable"]:
        counts["first_unusable"] = UNUSABLE["first"]
    return counts


def _parse_text(text: str) -> Config:
    """The loader on text in memory: TOML syntax errors refuse like `load_config` does."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"fuzz.toml: invalid TOML: {exc}") from None
    return parse_config(data, source="fuzz.toml")


def fuzz_config_toml(n: int, seed: int, folder: Path | None = None) -> dict:
    """`n` byte-mutated TOML documents: every 10th as a file through `load_config` (raw
    bytes, written into `folder`), the others as UTF-8 text through tomllib + `parse_config`."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        where = Path(folder or tmp) / "fuzz.toml"
        gen = Mutator([f.read_bytes() for f in example_files()], seed=seed, max_random=200)
        counts = {"fed": 0, "files": 0, "accepted": 0, "refused": 0, "unusable": 0}
        counts["undecodable_escaped"] = 0
        for i in range(n):
            data = gen.generate()
            counts["fed"] += 1
            if i % 10:
                text = data.decode("utf-8", "ignore")
                counts[_outcome(lambda text=text: _parse_text(text))] += 1
                continue
            where.write_bytes(data)
            counts["files"] += 1
            try:
                counts[_outcome(lambda: load_config(where))] += 1
            except UnicodeDecodeError:  # a loader bug, asserted in tests/test_found_bugs.py
                counts["undecodable_escaped"] += 1
    if counts["unusable"]:
        counts["first_unusable"] = UNUSABLE["first"]
    return counts


# -- tests ----------------------------------------------------------------------------------


def test_example_configs_are_accepted():
    for f in example_files():
        check_accepted(load_config(f))


def test_config_tables_fuzz():
    counts = fuzz_config_tables(N_INPUTS, seed=6)
    assert counts["unusable"] == 0, UNUSABLE
    assert counts["fed"] == N_INPUTS == counts["accepted"] + counts["refused"]
    assert counts["refused"] > N_INPUTS // 2 and counts["accepted"] > N_INPUTS // 20


def test_config_toml_fuzz(tmp_path):
    counts = fuzz_config_toml(N_INPUTS, seed=6, folder=tmp_path)
    assert counts["unusable"] == 0, UNUSABLE
    outcomes = counts["accepted"] + counts["refused"] + counts["undecodable_escaped"]
    assert counts["fed"] == N_INPUTS == outcomes
    assert counts["refused"] > N_INPUTS // 5 and counts["accepted"] > N_INPUTS // 20


_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
)
_values = st.recursive(
    _scalars.filter(lambda v: v is not None),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=12,
)


SIM_DOC = tomllib.loads((CONFIG_DIR / "sim.toml").read_text())


@settings(max_examples=N_EXAMPLES, derandomize=True, deadline=None, database=None)
@given(
    section=st.sampled_from(["safety", "interaction", "bus", "recording", "users", "robots"]),
    value=_values,
)
def test_any_value_in_any_section(section, value):
    doc = copy.deepcopy(SIM_DOC)
    doc[section] = value
    assert _outcome(lambda: parse_config(doc)) != "unusable", UNUSABLE


def test_unreadable_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError):
        load_config(tmp_path / "missing.toml")
    (tmp_path / "bad.toml").write_bytes(b"a = [")
    with pytest.raises(ConfigError):
        load_config(tmp_path / "bad.toml")
