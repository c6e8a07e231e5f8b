"""PocketSphinx on the command grammar across synthetic voices: which verb each utterance
becomes, and the real-time factor, per espeak-ng voice and speed.

Each phrase is spoken by espeak-ng (tests.peers.speaker), decoded through the listener's own
path (endpointer -> JSGF decoder, drivers.speech_pocketsphinx) and parsed by the command
grammar; a phrase counts as right when it parses to the verb (and count) it was said as.
Synthetic voices are not people: this bounds the decoder, it does not replace recordings.

Usage: python -m benchmarks.speech_pocketsphinx [--quick] [--out results/speech_pocketsphinx.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time
from pathlib import Path

from drivers.speech_listener import read_wav
from drivers.speech_pocketsphinx import SphinxListener
from pointd.core.speech import NotUnderstood, parse
from tests.peers.speaker import RATE, speak

PHRASES = ["you", "you and another two", "number three", "go there",
           "go two meters in this direction", "land", "stop"]  # fmt: skip
VOICES = ["en-us", "en-us+m3", "en-us+m7", "en-us+f2", "en-us+f4", "en", "en-gb-x-rp"]
SPEEDS = [140, 175, 210]


def _verb(text: str) -> tuple[str, int] | None:
    try:
        u = parse(text)
    except NotUnderstood:
        return None
    return (u.verb, u.count)


def run(voices: list[str], speeds: list[int]) -> dict:
    listener = SphinxListener(microphone=False)
    rec = listener.recognizer()
    rows, rtf = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for voice in voices:
            for speed in speeds:
                for phrase in PHRASES:
                    wav = Path(tmp, "u.wav")
                    speak(phrase, wav, voice=voice, speed=speed)
                    pcm = read_wav(str(wav))
                    t0, heard = time.perf_counter(), []
                    for i in range(0, len(pcm), RATE // 5):
                        if (got := listener.accept(rec, pcm[i : i + RATE // 5])) is not None:
                            heard.append(got)
                    rtf.append((time.perf_counter() - t0) / (len(pcm) / 2 / RATE))
                    ok = len(heard) == 1 and _verb(heard[0]) == _verb(phrase)
                    rows.append({"voice": voice, "speed": speed, "said": phrase,
                                 "heard": heard, "right": ok})  # fmt: skip
    per_voice = {}
    for voice in voices:
        r = [x["right"] for x in rows if x["voice"] == voice]
        per_voice[voice] = sum(r) / len(r)
    per_phrase = {p: sum(x["right"] for x in rows if x["said"] == p) / sum(x["said"] == p for x in rows)
                  for p in PHRASES}  # fmt: skip
    return {
        "accuracy": sum(x["right"] for x in rows) / len(rows),
        "per_voice": per_voice,
        "per_phrase": per_phrase,
        "rtf": {"median": statistics.median(rtf), "max": max(rtf)},
        "rows": rows,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="two voices, one speed")
    ap.add_argument("--out", default="results/speech_pocketsphinx.json")
    a = ap.parse_args()
    res = run(VOICES[:2] if a.quick else VOICES, [175] if a.quick else SPEEDS)
    res["machine"] = platform.machine()
    print(f"right verb: {res['accuracy']:.0%} of {len(res['rows'])} utterances")
    worst = min(res["per_voice"], key=res["per_voice"].get)
    print(f"per voice: median {statistics.median(res['per_voice'].values()):.0%}, "
          f"worst {res['per_voice'][worst]:.0%} ({worst})")  # fmt: skip
    for p, acc in res["per_phrase"].items():
        print(f"  {p!r:<36} {acc:.0%}")
    for x in res["rows"]:
        if not x["right"]:
            print(f"  wrong: {x['voice']} {x['speed']} said {x['said']!r} heard {x['heard']}")
    print(f"real-time factor: median {res['rtf']['median']:.3f}, worst {res['rtf']['max']:.3f}")
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
