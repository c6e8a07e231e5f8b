"""The dashboard's rules without a browser: who logs in, who may stop, where it may serve."""

from __future__ import annotations

import json
import ssl
import threading
import urllib.error
import urllib.request

import pytest

from pointd.dashboard.server import Accounts, Dashboard
from tests.test_bus_schema import REPO
from tests.test_security import pki  # noqa: F401  (the test PKI fixture)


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
    with pytest.raises(ValueError, match="needs logins and TLS"):  # passwords never in clear
        Dashboard(cfg, str(tmp_path / "sim.toml"), host="0.0.0.0", port=0)


def test_without_logins_it_is_view_only_and_serves_loopback_only(tmp_path):
    cfg, path = config(tmp_path)
    assert not Accounts.from_config(cfg).required
    with pytest.raises(ValueError, match="needs logins"):
        Dashboard(cfg, str(path), host="0.0.0.0", port=0)


class Reader:
    """A stand-in bus reader: this test is about HTTP and TLS, not the bus."""

    def on_raw(self, topic, callback, node=None):
        return self

    def close(self):
        pass


def test_beyond_this_machine_it_serves_https_with_the_daemons_certificate(tmp_path, pki):  # noqa: F811
    leaf = pki.leaf("server")
    security = (
        f'credentials = "{pki.folder / "credentials.txt"}"\noperators = ["alice"]\n'
        f'tls_ca = "{leaf["ca"]}"\ntls_cert = "{leaf["cert"]}"\ntls_key = "{leaf["key"]}"\n'
    )
    cfg, path = config(tmp_path, security)
    dash = Dashboard(cfg, str(path), host="127.0.0.1", port=0, reader=Reader())
    threading.Thread(target=dash.serve, daemon=True).start()
    try:
        assert dash.url.startswith("https://")
        ctx = ssl.create_default_context(cafile=leaf["ca"])
        page = urllib.request.urlopen(dash.url + "login", context=ctx, timeout=10)
        assert page.status == 200 and b"Log in" in page.read()
        opener = urllib.request.build_opener(urllib.request.HTTPSHandler(context=ctx))
        with pytest.raises(urllib.error.HTTPError) as err:  # plain fetch: login needed
            opener.open(dash.url + "api/hello", timeout=10)
        assert err.value.code == 401
        token = dash.login("alice", "s3cret")
        req = urllib.request.Request(
            dash.url + "api/hello", headers={"Cookie": f"pointd_session={token}"}
        )
        hello = json.loads(opener.open(req, timeout=10).read())
        assert hello["user"] == "alice" and hello["role"] == "operator"
    finally:
        dash.close()
