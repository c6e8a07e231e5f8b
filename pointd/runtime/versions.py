"""Refuse a too-old installed dependency with one line that says what to run.

The floors are pointd's own Requires-Dist (the installed distribution's metadata, which is
pyproject.toml's `dependencies` and extras; pyproject.toml itself when pointd runs from a source
tree that was not installed), so there is one table: pyproject.toml, where a comment beside each
floor names the API that sets it and the source checked. pip enforces the floors at install; this
catches an environment changed afterwards (another install downgraded a package, `--no-deps`, a
distribution's system package). `pointd` and `pointctl` check every required dependency once at
start (pointd.cli); a driver or an optional way in checks its own package at its import.
"""

from __future__ import annotations

import functools
import importlib.metadata
import tomllib
from pathlib import Path

from packaging.requirements import InvalidRequirement, Requirement
from packaging.utils import canonicalize_name
from packaging.version import InvalidVersion, Version

_PYPROJECT = Path(__file__).resolve().parents[2] / "pyproject.toml"


def _requirement_lines() -> list[str]:
    """pointd's requirements: the installed metadata, else the source tree's pyproject.toml."""
    try:
        lines = importlib.metadata.requires("pointd")
    except importlib.metadata.PackageNotFoundError:
        lines = None
    if lines is not None:
        return lines
    try:
        project = tomllib.loads(_PYPROJECT.read_text())["project"]
    except (OSError, KeyError, tomllib.TOMLDecodeError):
        return []
    return [*project.get("dependencies", ()), *(
        line for extra in project.get("optional-dependencies", {}).values() for line in extra
    )]


def parse_floors(lines: list[str]) -> tuple[dict[str, Version], frozenset[str]]:
    """(floor of each named package, the packages required without an extra) from
    requirement lines; a package named twice (main and an extra) keeps the higher floor."""
    floors: dict[str, Version] = {}
    required: set[str] = set()
    for line in lines:
        try:
            req = Requirement(line)
        except InvalidRequirement:
            continue
        name = canonicalize_name(req.name)
        if req.marker is None or req.marker.evaluate({"extra": ""}):
            required.add(name)
        for spec in req.specifier:
            if spec.operator in (">=", "~=", "=="):
                floor = Version(spec.version)
                floors[name] = max(floors.get(name, floor), floor)
    return floors, frozenset(required)


@functools.cache
def floors() -> dict[str, Version]:
    """The floor of every package pointd names (canonical name -> version)."""
    return parse_floors(_requirement_lines())[0]


@functools.cache
def required() -> frozenset[str]:
    """The packages pointd needs without an extra (canonical names)."""
    return parse_floors(_requirement_lines())[1]


def installed(dist: str) -> str | None:
    """The installed version of distribution `dist`, or None if it is not installed."""
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def version_problem(
    dist: str, version: str | None, *, needed_by: str = "pointd", why: str = ""
) -> str | None:
    """Why `version` of `dist` cannot serve (one line with the pip command), or None if it can.

    A pre-release of the floor (0.1.32rc1) is older than it, as in PEP 440. A package without
    a floor in pointd's requirements is only required to be installed.
    """
    floor = floors().get(canonicalize_name(dist))
    pin = f"{dist}>={floor}" if floor is not None else dist
    need = f"{needed_by} needs {pin}" + (f" ({why})" if why else "")
    fix = f"pip install -U '{pin}'"
    if version is None:
        return f"{dist} is not installed: {need}; install it with: {fix}"
    try:
        found = Version(version.strip())
    except InvalidVersion:
        return f"{dist} version {version!r} not understood: {need}; reinstall it with: {fix}"
    if floor is not None and found < floor:
        return f"{dist} {version} is too old: {need}; upgrade it with: {fix}"
    return None


def problem(dist: str, *, needed_by: str = "pointd", why: str = "") -> str | None:
    """`version_problem` for the installed version of `dist`."""
    return version_problem(dist, installed(dist), needed_by=needed_by, why=why)


def require(dist: str, *, needed_by: str = "pointd", why: str = "") -> None:
    """Raise ImportError with one line if `dist` is missing or older than its floor."""
    message = problem(dist, needed_by=needed_by, why=why)
    if message is not None:
        raise ImportError(message)


def problems() -> list[str]:
    """One line for each required package that is missing or older than its floor."""
    return [p for dist in sorted(required()) if (p := problem(dist)) is not None]
