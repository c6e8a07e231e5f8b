"""The offline recognizer's side of spoken commands: its restricted grammar covers exactly what
the command grammar accepts, recognized text reaches a real Supervisor as `say` and comes
back as a `heard` event, the `[speech]` section is validated, and a missing extra is named."""

from __future__ import annotations

import asyncio
import builtins
import os
import tomllib
import wave
from pathlib import Path

import pytest

from drivers.speech_vosk import MISSING, SpokenCommands, VoskListener, grammar_phrases
from pointd.core.speech import WAKE_WORDS, parse
from pointd.runtime.config import ConfigError, parse_config

REPO = Path(__file__).resolve().parents[1]


def test_every_grammar_phrase_parses():
    phrases = grammar_phrases()
    assert "you and another two" in phrases and "go there" in phrases and phrases[-1] == "[unk]"
    for p in phrases:
        if p == "[unk]" or p in WAKE_WORDS:
            continue
        parse(p)  # raises if the recognizer could hear something the grammar refuses


def _config(extra: str) -> dict:
    data = tomllib.loads((REPO / "config" / "sim.toml").read_text() + extra)
    data["bus"] = {"enabled": False}
    return data


def test_speech_section_is_validated():
    with pytest.raises(ConfigError, match=r"^speech.model: missing"):
        parse_config(_config("[speech]\nrecognizer = \"vosk\"\n"))
    with pytest.raises(ConfigError, match=r"^speech.user: 'bob' is not a configured user"):
        parse_config(_config('[speech]\nmodel = "m"\nuser = "bob"\n'))
    with pytest.raises(ConfigError, match=r"^speech.recognizer: must be one of"):
        parse_config(_config('[speech]\nrecognizer = "cloud"\nmodel = "m"\n'))
    parse_config(_config('[speech]\nrecognizer = "none"\n'))


def test_missing_speech_extra_names_it(monkeypatch):
    real = builtins.__import__

    def no_vosk(name, *a, **k):
        if name == "vosk":
            raise ImportError("No module named 'vosk'")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_vosk)
    with pytest.raises(RuntimeError) as exc:
        VoskListener("/nonexistent")
    assert str(exc.value) == MISSING
    assert "pip install 'pointd[speech]'" in MISSING


async def test_recognized_text_becomes_say_on_a_real_daemon():
    from pointd.runtime.daemon import Supervisor
    from pointd.runtime.sdnotify import Notifier
    from tests.peers import wait_until

    data = _config("")
    data["users"][0]["imu"]["target"] = [2.0, 0.5, 1.0]
    sup = Supervisor(parse_config(data), notifier=Notifier(None))
    stop = asyncio.Event()
    task = asyncio.create_task(sup.run(stop))
    try:
        await wait_until(lambda: sup.running, 10, "the daemon")
        spoken = SpokenCommands(sup)
        early = spoken.on_text("you", 0.12)
        assert early["ok"] is False and "no hovering robot" in early["detail"]
        sup.command("takeoff", {"robot": "sim1"})
        snap = lambda: sup.engine.snapshot(sup.clock())  # noqa: E731
        await wait_until(lambda: snap()["robots"]["sim1"]["state"] == "autonomous", 20, "sim1 up")
        await asyncio.sleep(1.0)
        assert spoken.on_text("you")["ok"] is True
        assert snap()["voice"]["selected"] == {"alice": ["sim1"]}
        assert spoken.on_text("go to the kitchen")["detail"].startswith("not understood")
        assert spoken.on_text("land")["ok"] is True
        await wait_until(lambda: snap()["robots"]["sim1"]["state"] in ("landing", "landed"), 10, "land")
        assert [e["recognizer_ms"] for e in spoken.heard] == [120.0, 0.0, 0.0, 0.0]
    finally:
        stop.set()
        await asyncio.wait_for(task, 20)


MODEL = os.environ.get("POINTD_VOSK_MODEL")
AUDIO = os.environ.get("POINTD_VOSK_AUDIO")  # a 16 kHz mono WAV of someone saying "land"


@pytest.mark.skipif(not (MODEL and AUDIO), reason="needs a Vosk model and a recording (env)")
def test_vosk_hears_land_in_a_recording():
    listener = VoskListener(MODEL)
    rec = listener.recognizer()
    with wave.open(AUDIO) as w:
        rec.AcceptWaveform(w.readframes(w.getnframes()))
    import json

    assert json.loads(rec.FinalResult())["text"] == "land"
