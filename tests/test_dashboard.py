"""The dashboard's rules without a browser: who logs in, who may stop, where it may serve."""

from __future__ import annotations

import pytest

from pointd.dashboard.server import Accounts, Dashboard
from tests.test_bus_schema import REPO


def config(tmp_path, security: str = ""):
    text = (REPO / "config" / "sim.toml").read_text()
    path = tmp_path / "sim.toml"
    path.write_text(f'{text}\n[bus.security]\nsocket = "{tmp_path / "s.sock"}"\n{security}')
    return _load(path), path


def _load(path):
    from pointd.runtime.config import load_config

    return load_config(str(path))


def test_accounts_come_from_the_daemons_credentials(tmp_path):
    (tmp_path / "creds.txt").write_text("olga:pw1\nvictor:pw2\n\n")
    cfg, _ = config(tmp_path, 'credentials = "creds.txt"\noperators = ["olga"]\n')
    acc = Accounts.from_config(cfg)
    assert acc.required and acc.check("olga", "pw1") and not acc.check("olga", "pw2")
    assert not acc.check("mallory", "") and acc.role("olga") == "operator"
    assert acc.role("victor") == "viewer" and acc.role(None) == "viewer"


def test_without_logins_it_is_view_only_and_serves_loopback_only(tmp_path):
    cfg, path = config(tmp_path)
    assert not Accounts.from_config(cfg).required
    with pytest.raises(ValueError, match="needs logins"):
        Dashboard(cfg, str(path), host="0.0.0.0", port=0)
