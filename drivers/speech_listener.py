"""What every offline recognizer of spoken commands (thesis 5.1.1) shares: the phrases of the
command grammar it is restricted to, the path from recognized text to the `say` command, and a
listener that takes audio from a microphone (sounddevice, on a PortAudio thread) or from 16-bit
mono PCM fed to it (a WAV file, tests) and recognizes on its own thread.

A recognizer driver (drivers.speech_vosk, drivers.speech_pocketsphinx) subclasses `Listener`
with `recognizer()` (build it) and `accept()` (one audio block in, a final text or None out).
"""

from __future__ import annotations

import asyncio
import logging
import queue
import threading
import time
import wave
from typing import Any

from drivers.passive import PassiveObserver
from pointd.core.engine import MAX_AGO_S
from pointd.core.speech import GRAMMAR, NUMBER_WORDS, WAKE_WORDS
from pointd.runtime import versions

log = logging.getLogger(__name__)


def import_extra(name: str, missing: str) -> Any:
    """Import `name`, or RuntimeError(`missing`): the one line that names the extra to install."""
    try:
        module = __import__(name)
    except (ImportError, OSError):  # sounddevice raises OSError without PortAudio
        raise RuntimeError(missing) from None
    if problem := versions.problem(name, needed_by="offline speech"):
        raise RuntimeError(problem)
    return module


def grammar_phrases() -> list[str]:
    """Every phrase the command grammar accepts, spelled out, plus "[unk]" (anything else)."""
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

    def on_text(self, text: str, recognizer_s: float = 0.0, heard_at: float | None = None) -> dict:
        """Send `text`, heard at `heard_at` (time.monotonic), as `say`; returns (and reports)
        what became of it."""
        args: dict[str, Any] = {"text": text}
        if heard_at is not None:
            args["spoken_s_ago"] = min(max(time.monotonic() - heard_at, 0.0), MAX_AGO_S)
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


class Listener(PassiveObserver):
    """Audio (microphone or fed PCM) -> a recognizer thread -> `say` commands on the loop."""

    missing = "offline speech needs the 'speech' extra: pip install 'pointd[speech]'"
    engine = "speech"

    def __init__(
        self,
        *,
        user: str | None = None,
        device: str | int | None = None,
        samplerate: int = 16000,
        microphone: bool = True,
    ) -> None:
        self.user, self.device, self.samplerate = user, device, samplerate
        self.microphone = microphone
        self._loop: asyncio.AbstractEventLoop | None = None
        self._audio: queue.Queue[tuple[float, bytes] | None] = queue.Queue(maxsize=200)
        self._threads: list[threading.Thread] = []
        self._stream: Any = None
        self.commands: SpokenCommands | None = None

    def recognizer(self) -> Any:
        """The engine's recognizer, restricted to the grammar's words (subclass)."""
        raise NotImplementedError

    def accept(self, rec: Any, pcm: bytes) -> str | None:
        """Feed one block of 16-bit mono PCM; a final recognized text, or None (subclass)."""
        raise NotImplementedError

    # -- observer ---------------------------------------------------------------------

    async def start(self, supervisor: Any) -> None:
        """Start recognizing; open the microphone unless audio is fed (`microphone=False`)."""
        self._loop = asyncio.get_running_loop()
        self.commands = SpokenCommands(supervisor, self.user)
        rec = self.recognizer()
        t = threading.Thread(target=self._recognize, args=(rec,), name=self.engine, daemon=True)
        t.start()
        self._threads.append(t)
        if not self.microphone:
            return
        sd = import_extra("sounddevice", self.missing)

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
        log.info("speech: listening on the microphone (%s)", self.engine)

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
            text = self.accept(rec, pcm)
            if text and text != "[unk]":
                latency = time.monotonic() - t_in
                assert self._loop is not None and self.commands is not None
                self._loop.call_soon_threadsafe(self.commands.on_text, text, latency, t_in)


def read_wav(path: str, samplerate: int = 16000) -> bytes:
    """The 16-bit mono PCM of a WAV file at `samplerate`; ValueError saying what is wrong."""
    with wave.open(path) as w:
        if (w.getnchannels(), w.getsampwidth(), w.getframerate()) != (1, 2, samplerate):
            raise ValueError(
                f"{path}: need 16-bit mono at {samplerate} Hz, got {w.getsampwidth() * 8}-bit "
                f"{w.getnchannels()}-channel at {w.getframerate()} Hz"
            )
        return w.readframes(w.getnframes())
