"""The unit file passes `systemd-analyze verify` with no output at all, and has what it must."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
UNIT = REPO / "systemd" / "pointd.service"
RULES = REPO / "systemd" / "99-crazyradio.rules"


def _verify(unit_text: str, tmp_path: Path) -> subprocess.CompletedProcess:
    exe = shutil.which("systemd-analyze")
    assert exe is not None, "systemd-analyze is required for this test"
    copy = tmp_path / "pointd.service"
    # ExecStart must name an existing binary: point it at this interpreter.
    copy.write_text(unit_text.replace("/usr/local/bin/pointd", f"{sys.executable} -m pointd"))
    return subprocess.run(
        [exe, "verify", str(copy)], capture_output=True, text=True, timeout=60, cwd=tmp_path
    )


def _directives(text: str) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in text.splitlines():
        m = re.match(r"^([A-Za-z]+)=(.*)$", line)
        if m:
            out.setdefault(m.group(1), []).append(m.group(2))
    return out


def test_unit_verifies_without_any_output(tmp_path):
    result = _verify(UNIT.read_text(), tmp_path)
    assert result.returncode == 0
    assert result.stdout == "" and result.stderr == "", result.stdout + result.stderr


def test_verify_would_catch_a_bad_key(tmp_path):
    # The check is only worth something if verify really reports problems it returns 0 for.
    text = UNIT.read_text().replace("[Service]\n", "[Service]\nWatchdogSecs=5\n")
    result = _verify(text, tmp_path)
    assert "WatchdogSecs" in result.stdout + result.stderr


def test_unit_has_the_required_shape():
    d = _directives(UNIT.read_text())
    assert d["Type"] == ["notify"]
    assert d["Restart"] == ["on-failure"]
    assert d["WatchdogSec"] and d["StateDirectory"] == ["pointd"]
    assert d["ProtectSystem"] == ["strict"] and d["DevicePolicy"] == ["closed"]
    assert "PrivateDevices" not in d
    assert d.get("DynamicUser") == ["yes"] or "User" in d
    allowed = " ".join(d["DeviceAllow"])
    for dev in ("usb_device", "ttyUSB", "ttyACM"):
        assert dev in allowed
    groups = " ".join(d["SupplementaryGroups"]).split()
    assert set(groups) <= {"dialout", "plugdev"}  # only groups a stock Debian has
    assert d["ExecStart"][0].startswith("/usr/local/bin/pointd run --config ")


@pytest.mark.parametrize("group", ["dialout", "plugdev"])
def test_supplementary_groups_exist_here(group):
    import grp

    grp.getgrnam(group)  # a missing group makes the unit fail with 216/GROUP


def test_udev_rule_matches_the_crazyradio():
    rules = [ln for ln in RULES.read_text().splitlines() if ln and not ln.startswith("#")]
    radio = [r for r in rules if 'ATTRS{idVendor}=="1915"' in r and 'ATTRS{idProduct}=="7777"' in r]
    assert len(radio) == 1
    assert 'SUBSYSTEM=="usb"' in radio[0] and 'GROUP="plugdev"' in radio[0]
    for rule in rules:  # every clause is KEY=="v", KEY{attr}=="v" or KEY="v"
        for clause in rule.split(", "):
            assert re.fullmatch(r'[A-Z]+(\{[A-Za-z]+\})?(==|=)"[^"]*"', clause), clause
