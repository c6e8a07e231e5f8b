"""The command socket with real users: a non-root daemon, a socket_group member, an outsider.

Users and a group are created for the test (useradd/groupadd, so it needs root; it is skipped
otherwise, saying so). Each role is a fresh interpreter that imports what it needs as root and
then drops to its user (setgroups, setgid, setuid) before it opens anything: the test's Python
may live where those users cannot read, and everything the daemon does with the socket (the
runtime directory, the bind, chmod/chown) happens as the unprivileged user. The runtime
directory is made as systemd's RuntimeDirectory= makes it: owned by the service user, 0750.
"""

from __future__ import annotations

import grp
import os
import pwd
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DAEMON, MEMBER, OUTSIDER, GROUP = (
    "pointdt-daemon",
    "pointdt-member",
    "pointdt-outsider",
    "pointdt-ops",
)

ROLE = r"""
import asyncio, grp, os, pwd, sys, threading
import zenoh
import click.testing
from pointd.cli import pointctl
from pointd.runtime.bus import Bus
from pointd.runtime.security import SecurityConfig

user, groups, role = sys.argv[1], [g for g in sys.argv[2].split(",") if g], sys.argv[3]
pw = pwd.getpwnam(user)
os.setgroups([grp.getgrnam(g).gr_gid for g in groups])
os.setgid(pw.pw_gid)
os.setuid(pw.pw_uid)
assert os.geteuid() != 0 and os.getegid() != 0
if role == "daemon":
    loop = asyncio.new_event_loop()
    threading.Thread(target=loop.run_forever, daemon=True).start()
    bus = Bus("nonroot", listen=[], security=SecurityConfig(socket_group=sys.argv[4]))
    try:
        bus.open(lambda name, args: {"done": name, "uid": os.geteuid()}, loop)
    except OSError as exc:
        print(f"refused: {exc}", flush=True)
        sys.exit(1)
    print("ready", flush=True)
    sys.stdin.read()
    bus.close()
else:
    sys.argv = ["pointctl", *sys.argv[4:]]
    pointctl.main()
"""


def _ensure_users() -> None:
    if shutil.which("useradd") is None or shutil.which("groupadd") is None:
        pytest.skip("useradd/groupadd not on this machine: cannot create the test users")
    try:
        grp.getgrnam(GROUP)
    except KeyError:
        subprocess.run(["groupadd", GROUP], check=True)
    for user, groups in ((DAEMON, GROUP), (MEMBER, GROUP), (OUTSIDER, "")):
        try:
            pwd.getpwnam(user)
        except KeyError:
            extra = ["-G", groups] if groups else []
            subprocess.run(["useradd", "-M", "-s", "/usr/sbin/nologin", *extra, user], check=True)


@pytest.fixture
def users() -> Iterator[None]:
    if os.geteuid() != 0:
        pytest.skip("needs root to create users and switch to them (useradd, setuid)")
    _ensure_users()
    yield
    for user in (DAEMON, MEMBER, OUTSIDER):
        subprocess.run(["userdel", user], capture_output=True)
    subprocess.run(["groupdel", GROUP], capture_output=True)


@pytest.fixture
def runtime_dir(users) -> Iterator[Path]:
    top = Path(tempfile.mkdtemp(prefix="pointd-users-"))
    top.chmod(0o755)
    rt = top / "rt"
    rt.mkdir(mode=0o750)
    pw = pwd.getpwnam(DAEMON)
    os.chown(rt, pw.pw_uid, pw.pw_gid)  # as RuntimeDirectory= leaves it
    yield rt
    shutil.rmtree(top, ignore_errors=True)


def role(rt: Path, user: str, groups: str, name: str, *argv: str, **kw) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO), "RUNTIME_DIRECTORY": str(rt)}
    for k in ("POINTD_CONNECT", "POINTD_SOCKET", "XDG_RUNTIME_DIR", "NUMBA_CACHE_DIR"):
        env.pop(k, None)
    return subprocess.Popen(
        [sys.executable, "-c", ROLE, user, groups, name, *argv],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd="/",
        env=env,
        **kw,
    )


def pointctl_as(rt: Path, user: str, groups: str, *argv: str) -> tuple[int, str]:
    p = role(rt, user, groups, "pointctl", "--timeout", "3", *argv)
    out, err = p.communicate(timeout=60)
    return p.returncode, out + err


def test_socket_group_members_command_a_non_root_daemon_outsiders_are_told_why(runtime_dir):
    d = role(runtime_dir, DAEMON, GROUP, "daemon", GROUP)
    try:
        line = d.stdout.readline()
        assert line.strip() == "ready", line
        sock = runtime_dir / "pointd.sock"
        assert sock.stat().st_uid == pwd.getpwnam(DAEMON).pw_uid  # bound by the non-root daemon
        assert sock.stat().st_gid == grp.getgrnam(GROUP).gr_gid
        # a member of socket_group, with no --connect: finds the socket and commands
        code, out = pointctl_as(runtime_dir, MEMBER, GROUP, "call", "land")
        assert code == 0 and '"done": "land"' in out, out
        code, out = pointctl_as(runtime_dir, MEMBER, GROUP, "status")
        assert code == 0 and "via:" in out and str(sock) in out, out
        # anyone else: refused, and told it is a permission matter, not "not running"
        code, out = pointctl_as(runtime_dir, OUTSIDER, "", "status")
        assert code == 4 and "permission denied" in out and "not running" not in out, out
        assert "Traceback" not in out
    finally:
        d.stdin.close()
        d.wait(15)


def test_a_daemon_outside_its_socket_group_says_how_to_fix_it(runtime_dir):
    d = role(runtime_dir, DAEMON, "", "daemon", GROUP)  # not in SupplementaryGroups
    out, err = d.communicate(timeout=60)
    assert d.returncode == 1, out + err
    assert "not a member" in out and "SupplementaryGroups" in out, out + err
    assert "Traceback" not in out + err
