"""Offline speech recognition for spoken commands (thesis 5.1.1) with Vosk, from a microphone.

The thesis used cloud speech-to-text and found its lag (up to 1.5 s) hurt the interaction;
Vosk (Kaldi) runs on the field laptop. The recognizer is restricted to the words of the
command grammar (pointd.core.speech, plus "[unk]" for anything else), which makes it both
faster and far less likely to hear a command in chatter. Every final result becomes the
`say` command for the configured user, with the pointing of that moment; what was heard,
whether it was understood, and the recognizer's latency (last audio block in -> text out)
go out as a `heard` event.

`VoskListener` is a daemon observer; audio comes from `sounddevice` (PortAudio) on a
thread, recognition runs on another, commands run on the event loop. Needs the `speech`
extra (``pip install 'pointd[speech]'``) and a Vosk model directory (`[speech] model`).
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from pathlib import Path
from typing import Any

from drivers.passive import PassiveObserver
from pointd.core.speech import GRAMMAR, NUMBER_WORDS, WAKE_WORDS
from pointd.runtime import versions

log = logging.getLogger(__name__)

MISSING = (
    "offline speech needs the 'speech' extra: pip install 'pointd[speech]' "
    "(Vosk and sounddevice), and a Vosk model directory as [speech] model"
)


def _import(name: str) -> Any:
    try:
        module = __import__(name)
    except (ImportError, OSError):  # sounddevice raises OSError without PortAudio
        raise RuntimeError(MISSING) from None
    if problem := versions.problem(name, needed_by="offline speech"):
        raise RuntimeError(problem)
    return module


def grammar_phrases() -> list[str]:
    """Every phrase the command grammar accepts, spelled out, for Vosk's restricted grammar."""
    numbers = [w for w, v in NUMBER_WORDS.items() if isinstance(v, int) and 1 <= v <= 20]
    out: set[str] = set()
    for patterns in GRAMMAR.values():
        for pattern in patterns:
            phrases = [[]]
            for tok in pattern:
                if tok in ("<int>", "<num>", "<id>"):
                    choices = numbers
                elif tok == "<m>":
                    choices = ["meters", "meter"]
                else:
                    choices = tok.split("|")
                phrases = [p + [c] for p in phrases for c in choices]
            out.update(" ".join(p) for p in phrases)
    out.update(WAKE_WORDS)
    return sorted(out) + ["[unk]"]


class SpokenCommands:
    """Recognized text -> the `say` command of `supervisor`, and a `heard` event (on its loop)."""

    def __init__(self, supervisor: Any, user: str | None = None) -> None:
        self.sup, self.user = supervisor, user
        self.heard: list[dict] = []

    def on_text(self, text: str, recognizer_s: float = 0.0) -> dict:
        """Send `text` as `say`; returns (and reports) what became of it."""
        args: dict[str, Any] = {"text": text}
        if self.user is not None:
            args["user"] = self.user
        t0 = time.monotonic()
        try:
            reply = self.sup.command("say", args)
            ok, detail = True, reply.get("verb")
        except ValueError as exc:  # CommandError: not understood or refused
            ok, detail = False, str(exc)
        entry = {
            "text": text,
            "ok": ok,
            "detail": detail,
            "recognizer_ms": round(recognizer_s * 1000.0, 1),
            "command_ms": round((time.monotonic() - t0) * 1000.0, 2),
        }
        self.heard.append(entry)
        self.sup.event("heard", **entry)
        (log.info if ok else log.warning)("speech: heard %r: %s", text, detail)
        return entry


class VoskListener(PassiveObserver):
    """Microphone -> Vosk -> `say` commands (see module docstring)."""

    def __init__(
        self,
        model: str,
        *,
        user: str | None = None,
        device: str | int | None = None,
        samplerate: int = 16000,
        restrict: bool = True,
    ) -> None:
        self.vosk = _import("vosk")
        if not Path(model, "am").is_dir() and not Path(model, "conf").is_dir():
            raise ValueError(f"speech.model: no Vosk model directory at {model}")
        self.model_path, self.user, self.device, self.samplerate = model, user, device, samplerate
        self.restrict = restrict
        self._sup: Any = None
        self._loop: Any = None
        self._audio: queue.Queue[tuple[float, bytes] | None] = queue.Queue(maxsize=200)
        self._threads: list[threading.Thread] = []
        self._stream: Any = None
        self.commands: SpokenCommands | None = None

    def recognizer(self) -> Any:
        """A KaldiRecognizer over the model, restricted to the grammar's words."""
        model = self.vosk.Model(self.model_path)
        if self.restrict:
            return self.vosk.KaldiRecognizer(model, self.samplerate, json.dumps(grammar_phrases()))
        return self.vosk.KaldiRecognizer(model, self.samplerate)

    # -- observer ---------------------------------------------------------------------

    async def start(self, supervisor: Any) -> None:
        """Open the microphone and start recognizing."""
        import asyncio

        self._loop = asyncio.get_running_loop()
        self.commands = SpokenCommands(supervisor, self.user)
        rec = self.recognizer()
        t = threading.Thread(target=self._recognize, args=(rec,), name="vosk", daemon=True)
        t.start()
        self._threads.append(t)
        sd = _import("sounddevice")

        def on_audio(data: Any, frames: int, when: Any, status: Any) -> None:
            try:
                self._audio.put_nowait((time.monotonic(), bytes(data)))
            except queue.Full:
                log.warning("speech: recognizer behind, audio dropped")

        self._stream = sd.RawInputStream(
            samplerate=self.samplerate, blocksize=self.samplerate // 10, device=self.device,
            dtype="int16", channels=1, callback=on_audio,
        )  # fmt: skip
        self._stream.start()
        log.info("speech: listening (Vosk model %s)", self.model_path)

    def feed(self, pcm: bytes) -> None:
        """Feed 16-bit mono PCM at `samplerate` (instead of a microphone: files, tests)."""
        self._audio.put((time.monotonic(), pcm))

    def close(self) -> None:
        """Stop the microphone and the recognizer."""
        if self._stream is not None:
            self._stream.stop()
            self._stream.close()
        self._audio.put(None)

    # -- threads ----------------------------------------------------------------------

    def _recognize(self, rec: Any) -> None:
        while (item := self._audio.get()) is not None:
            t_in, pcm = item
            if rec.AcceptWaveform(pcm):
                text = json.loads(rec.Result()).get("text", "")
                if text and text != "[unk]":
                    latency = time.monotonic() - t_in
                    self._loop.call_soon_threadsafe(self.commands.on_text, text, latency)
