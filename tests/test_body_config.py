"""`[users.body] height = ...` in the config, "auto" ray delay, and what check-config shows."""

from __future__ import annotations

import pytest
from click.testing import CliRunner

from pointd.cli.main import cli
from pointd.core.pointing import BodyModel
from pointd.runtime.config import ConfigError, parse_config


def _doc(body: dict, **interaction) -> dict:
    return {
        "users": [{"name": "alice", "body": body, "imu": {"kind": "sim", "arm": "left"}}],
        "robots": [{"name": "cf1", "kind": "sim"}],
        "interaction": interaction,
    }


def test_height_derives_the_body_and_explicit_lengths_win():
    body = parse_config(_doc({"height": 1.80})).engine.users[0].body
    assert body == BodyModel.from_height(1.80, "left")
    body = parse_config(_doc({"height": 1.80, "arm_length": 0.75})).engine.users[0].body
    assert body.arm_length == 0.75
    assert body.shoulder_height == BodyModel.from_height(1.80).shoulder_height


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ({"height": "tall"}, "users[0].body.height: must be a number"),
        ({"height": 7.0}, "users[0].body.height: must be a stature"),
        ({"height": 1.6, "arm_length": 0.1}, "users[0].body.arm_length: must exceed"),
    ],
)
def test_bad_heights_name_the_key(body, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        parse_config(_doc(body))


def test_ray_delay_auto_or_seconds_in_toml():
    ic = parse_config(_doc({}, loc_ray_delay_s="auto")).engine.interaction
    assert ic.loc_ray_delay_s == "auto"
    assert parse_config(_doc({}, loc_ray_delay_s=0.1)).engine.interaction.loc_ray_delay_s == 0.1
    with pytest.raises(ConfigError, match="interaction.loc_ray_delay_s"):
        parse_config(_doc({}, loc_ray_delay_s="soon"))


def test_check_config_shows_the_derived_lengths(tmp_path, monkeypatch):
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path))
    path = tmp_path / "p.toml"
    path.write_text(
        '[[users]]\nname = "alice"\n[users.body]\nheight = 1.80\n[users.imu]\nkind = "sim"\n'
        '[[robots]]\nname = "cf1"\nkind = "sim"\n'
    )
    r = CliRunner().invoke(cli, ["check-config", "--no-devices", str(path)])
    assert r.exit_code == 0, r.output
    assert "alice: shoulder height 1.472 m, shoulder-to-eye 0.212 m, arm 0.697 m" in r.output
    assert "(config)" in r.output
