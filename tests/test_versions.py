"""Dependency floors: one table (pointd's own requirements), and a too-old package refused in one line."""

from __future__ import annotations

import importlib.metadata
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from packaging.utils import canonicalize_name
from packaging.version import Version

from pointd.runtime import versions

REPO = Path(__file__).resolve().parents[1]


def _pyproject() -> tuple[list[str], list[str]]:
    """pyproject.toml's (dependencies, the extras' lines)."""
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    extras = [line for extra in project["optional-dependencies"].values() for line in extra]
    return project["dependencies"], extras


def test_checker_floors_are_pyprojects():
    """The checker reads the installed metadata; it must say what pyproject.toml says
    (a mismatch: the install is stale, run pip install -e . again)."""
    main, extras = _pyproject()
    floors = versions.parse_floors([*main, *extras])[0]
    assert versions.floors() == floors
    assert versions.required() == versions.parse_floors(main)[1]
    for name in ("numpy", "bleak", "bleak-retry-connector", "cflib", "eclipse-zenoh", "foxglove-sdk"):
        assert name in versions.required() and name in floors


def test_every_third_party_import_has_a_floor():
    """Each package pointd/ or drivers/ imports is a dependency with a floor (or the stdlib)."""
    import ast

    dists = importlib.metadata.packages_distributions()
    floors = versions.floors()
    missing = set()
    for path in [*REPO.glob("pointd/**/*.py"), *REPO.glob("drivers/**/*.py")]:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                tops = [a.name.split(".")[0] for a in node.names]
            elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
                tops = [node.module.split(".")[0]]
            else:
                continue
            for top in tops:
                if top in sys.stdlib_module_names or top in ("pointd", "drivers"):
                    continue
                names = {d.lower() for d in dists.get(top, [top])}
                if not any(canonicalize_name(n) in floors for n in names):
                    missing.add(f"{top} ({path.relative_to(REPO)})")
    assert not missing, f"imported but not in pyproject.toml with a floor: {sorted(missing)}"


@pytest.mark.parametrize(
    ("version", "refused"),
    [("0.29.9", True), ("0.30.0rc1", True), ("0.30.0", False), ("0.30.0.post1", False),
     ("1.0", False), ("garbage", True), (None, True)],
)  # fmt: skip
def test_version_problem(version, refused):
    msg = versions.version_problem("foxglove-sdk", version)
    assert (msg is not None) is refused
    if msg:
        assert "\n" not in msg and "pip install -U 'foxglove-sdk>=0.30'" in msg


def test_too_old_version_refused_with_one_line(monkeypatch):
    real = importlib.metadata.version
    monkeypatch.setattr(
        importlib.metadata, "version", lambda d: "1.3.0" if d == "bleak-retry-connector" else real(d)
    )
    assert versions.problems() == [
        "bleak-retry-connector 1.3.0 is too old: pointd needs bleak-retry-connector>=4.7; "
        "upgrade it with: pip install -U 'bleak-retry-connector>=4.7'"
    ]
    with pytest.raises(ImportError, match=r"^bleak-retry-connector 1\.3\.0 is too old"):
        versions.require("bleak-retry-connector")


def test_floor_met_by_this_install():
    assert versions.problems() == []
    assert all(Version(importlib.metadata.version(d)) >= versions.floors()[d] for d in versions.required())


def test_cli_refuses_a_too_old_package_in_one_line(tmp_path):
    """An eclipse-zenoh 0.11 (its metadata first on the path): `pointd` prints one line, exits 1."""
    dist = tmp_path / "eclipse_zenoh-0.11.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: eclipse-zenoh\nVersion: 0.11.0\n")
    code = f"import sys; sys.path.insert(0, {str(tmp_path)!r}); import pointd.cli.main"
    res = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 1, res  # sys.exit(message)
    assert res.stderr.strip().splitlines() == [
        "pointd: eclipse-zenoh 0.11.0 is too old: pointd needs eclipse-zenoh>=1.10; "
        "upgrade it with: pip install -U 'eclipse-zenoh>=1.10'"
    ]


def test_optional_way_in_refuses_a_too_old_package(monkeypatch):
    """The MQTT lights' aiomqtt and the ArUco camera's OpenCV are checked where they are loaded."""
    from drivers import aruco_camera, mqtt_things

    real = importlib.metadata.version
    monkeypatch.setattr(importlib.metadata, "version", lambda d: "1.2.0" if d == "aiomqtt" else real(d))
    with pytest.raises(RuntimeError, match=r"^aiomqtt 1\.2\.0 is too old: pointing at things over MQTT"):
        mqtt_things._aiomqtt()
    import cv2
    monkeypatch.setattr(cv2, "__version__", "4.6.0")
    with pytest.raises(RuntimeError, match=r"^opencv-python-headless 4\.6\.0 is too old: ArUco needs"):
        aruco_camera.cv2_module()
