"""PocketSphinx hears the thesis's commands: espeak-ng speaks each into a 16 kHz mono WAV, the
listener's real path (endpointer -> grammar-restricted decoder -> `say`) carries it into a real
Supervisor over simulated robots, and the command's effect is checked on the engine's state.
Real-time factor and utterance-to-command latency are printed (median and worst).

The synthetic voice is US English (espeak-ng `en-us`) over a -60 dBFS noise floor, as a
microphone never delivers digital silence; the WAV is fed at real time, as a microphone would.
"""

from __future__ import annotations

import asyncio
import statistics
import threading
import time
import tomllib
from pathlib import Path

import pytest

from drivers.speech_listener import read_wav
from tests.peers.speaker import AVAILABLE, RATE, speak

REPO = Path(__file__).resolve().parents[1]
BLOCK = RATE // 10  # 100 ms blocks, as the microphone stream delivers them

needs_espeak = pytest.mark.skipif(
    not AVAILABLE, reason="needs espeak-ng (apt-get install espeak-ng)"
)
ps = pytest.importorskip("pocketsphinx", reason="needs pocketsphinx (pip install 'pointd[speech]')")

from drivers.speech_pocketsphinx import SphinxListener, jsgf  # noqa: E402

# what is said, and the verb the engine must carry out
UTTERANCES = [
    ("you and another two", "select"),
    ("go there", "go_there"),
    ("stop", "stop"),
    ("you", "select"),
    ("land", "land"),
]


def test_grammar_is_valid_jsgf_over_known_words():
    listener = SphinxListener(microphone=False)
    rec = (
        listener.recognizer()
    )  # raises if the grammar fails to parse or a word is not in the dictionary
    assert rec.decoder.current_search() == "pointd"
    assert "you and another two" in jsgf() and "[unk]" not in jsgf()


@needs_espeak
def test_real_time_factor(tmp_path):
    """Each WAV through the listener's recognizer as fast as it goes: decode time / audio time."""
    listener = SphinxListener(microphone=False)
    rec = listener.recognizer()
    rtf, texts = [], {}
    for text, _verb in UTTERANCES:
        wav = tmp_path / f"{text.replace(' ', '_')}.wav"
        speak(text, wav)
        pcm = read_wav(str(wav))
        t0, heard = time.perf_counter(), []
        for i in range(0, len(pcm), 2 * BLOCK):
            if (got := listener.accept(rec, pcm[i : i + 2 * BLOCK])) is not None:
                heard.append(got)
        rtf.append((time.perf_counter() - t0) / (len(pcm) / 2 / RATE))
        texts[text] = heard
    print(f"\nheard: {texts}")
    print(f"real-time factor: median {statistics.median(rtf):.3f}, worst {max(rtf):.3f}")
    assert all(len(h) == 1 for h in texts.values()), texts  # one utterance each, no more
    assert max(rtf) < 1.0  # faster than real time, or it cannot keep up with a microphone


def test_speech_section_selects_pocketsphinx():
    from drivers.modalities import observers
    from pointd.runtime.config import ConfigError, parse_config

    data = _config()
    data["speech"]["samplerate"] = 8000
    with pytest.raises(ConfigError, match=r"^speech.samplerate: pocketsphinx's model needs 16000"):
        parse_config(data)
    data["speech"] = {"recognizer": "pocketsphinx", "model": "/nonexistent"}
    with pytest.raises(ValueError, match=r"^speech.model: no PocketSphinx acoustic model"):
        observers(parse_config(data))
    data["speech"] = {"model": "m"}  # the default stays Vosk
    assert parse_config(data).raw["speech"].get("recognizer", "vosk") == "vosk"


def test_missing_pocketsphinx_names_the_extra(monkeypatch):
    import builtins

    from drivers.speech_pocketsphinx import MISSING

    real = builtins.__import__

    def without(name, *a, **k):
        if name == "pocketsphinx":
            raise ImportError("No module named 'pocketsphinx'")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", without)
    with pytest.raises(RuntimeError) as exc:
        SphinxListener()
    assert str(exc.value) == MISSING and "pip install 'pointd[speech]'" in MISSING


def _config() -> dict:
    data = tomllib.loads((REPO / "config" / "sim.toml").read_text())
    data["bus"] = {"enabled": False}
    data["users"][0]["imu"]["target"] = [2.0, 0.5, 1.0]  # alice points at sim1
    third = dict(
        data["robots"][1], name="sim3", frame={"x": 3.0, "y": 2.0, "z": 0.0, "yaw_deg": 0.0}
    )
    data["robots"].append(third)
    data["speech"] = {"recognizer": "pocketsphinx", "user": "alice"}
    return data


@needs_espeak
async def test_spoken_commands_reach_the_engine(tmp_path):
    from drivers.modalities import observers
    from pointd.runtime.config import parse_config
    from pointd.runtime.daemon import Supervisor
    from pointd.runtime.sdnotify import Notifier
    from tests.peers import wait_until

    config = parse_config(_config())
    (listener,) = [o for o in observers(config) if isinstance(o, SphinxListener)]
    listener.microphone = False  # the WAVs stand in for the microphone
    sup = Supervisor(config, notifier=Notifier(None))
    heard_at: list[float] = []
    event = sup.event

    def timed_event(kind, /, **data):
        if kind == "heard":
            heard_at.append(time.monotonic())
        event(kind, **data)

    sup.event = timed_event
    stop = asyncio.Event()
    task = asyncio.create_task(sup.run(stop))
    try:
        await wait_until(lambda: sup.running, 10, "the daemon")
        snap = lambda: sup.engine.snapshot(sup.clock())  # noqa: E731
        for r in ("sim1", "sim2", "sim3"):
            sup.command("takeoff", {"robot": r})
        await wait_until(
            lambda: all(s["state"] == "autonomous" for s in snap()["robots"].values()), 30, "all up"
        )
        await listener.start(sup)
        latency, results = [], []
        for n, (text, verb) in enumerate(UTTERANCES):
            wav = tmp_path / f"{n}.wav"
            end = speak(text, wav)
            pcm = read_wav(str(wav))
            fed_end: list[float] = []

            def feeder(pcm=pcm, end=end, fed_end=fed_end):  # paced like a microphone
                t0 = time.monotonic()
                for k, i in enumerate(range(0, len(pcm) // 2, BLOCK)):
                    delay = t0 + (k + 1) * BLOCK / RATE - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    listener.feed(pcm[2 * i : 2 * (i + BLOCK)])
                    if i <= end < i + BLOCK:
                        fed_end.append(time.monotonic())

            th = threading.Thread(target=feeder)
            th.start()
            await wait_until(
                lambda n=n: len(listener.commands.heard) > n, 20, f"a result for {text!r}"
            )
            th.join()
            entry = listener.commands.heard[n]
            results.append((text, entry["text"], entry["detail"]))
            latency.append(heard_at[n] - fed_end[0])
            assert entry["ok"] is True and entry["detail"] == verb, (text, entry)
            if n == 0:
                assert sorted(snap()["voice"]["selected"]["alice"]) == ["sim1", "sim2", "sim3"]
        await wait_until(
            lambda: snap()["robots"]["sim1"]["state"] in ("landing", "landed"), 10, "land"
        )
        ms = [round(1000 * v) for v in latency]
        rec_ms = [e["recognizer_ms"] for e in listener.commands.heard]
        print(f"\nheard: {results}")
        print(
            f"end of speech -> command (ms): {ms}; median {statistics.median(ms)}, worst {max(ms)}"
        )
        print(
            f"last block in -> text (ms): {rec_ms}; median {statistics.median(rec_ms)}, worst {max(rec_ms)}"
        )
    finally:
        listener.close()
        stop.set()
        await asyncio.wait_for(task, 20)
