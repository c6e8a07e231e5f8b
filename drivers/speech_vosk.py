"""Offline speech recognition for spoken commands (thesis 5.1.1) with Vosk, from a microphone.

The thesis used cloud speech-to-text and found its lag (up to 1.5 s) hurt the interaction;
Vosk (Kaldi) runs on the field laptop. The recognizer is restricted to the words of the
command grammar (pointd.core.speech, plus "[unk]" for anything else), which makes it both
faster and far less likely to hear a command in chatter. Every final result becomes the
`say` command for the configured user, with the pointing of that moment; what was heard,
whether it was understood, and the recognizer's latency (last audio block in -> text out)
go out as a `heard` event.

`VoskListener` is a daemon observer (drivers.speech_listener: microphone, threads, the path
to `say`). Needs the `speech`
extra (``pip install 'pointd[speech]'``) and a Vosk model directory (`[speech] model`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from drivers.speech_listener import Listener, SpokenCommands, grammar_phrases, import_extra

__all__ = ["MISSING", "SpokenCommands", "VoskListener", "grammar_phrases"]

MISSING = (
    "offline speech needs the 'speech' extra: pip install 'pointd[speech]' "
    "(Vosk and sounddevice), and a Vosk model directory as [speech] model"
)


class VoskListener(Listener):
    """Microphone -> Vosk -> `say` commands (see module docstring)."""

    missing = MISSING
    engine = "vosk"

    def __init__(
        self,
        model: str,
        *,
        user: str | None = None,
        device: str | int | None = None,
        samplerate: int = 16000,
        restrict: bool = True,
        microphone: bool = True,
    ) -> None:
        self.vosk = import_extra("vosk", MISSING)
        if not Path(model, "am").is_dir() and not Path(model, "conf").is_dir():
            raise ValueError(f"speech.model: no Vosk model directory at {model}")
        super().__init__(user=user, device=device, samplerate=samplerate, microphone=microphone)
        self.model_path, self.restrict = model, restrict

    def recognizer(self) -> Any:
        """A KaldiRecognizer over the model, restricted to the grammar's words."""
        model = self.vosk.Model(self.model_path)
        if self.restrict:
            return self.vosk.KaldiRecognizer(model, self.samplerate, json.dumps(grammar_phrases()))
        return self.vosk.KaldiRecognizer(model, self.samplerate)

    def accept(self, rec: Any, pcm: bytes) -> str | None:
        """Vosk's final result when this block ends an utterance."""
        if rec.AcceptWaveform(pcm):
            return json.loads(rec.Result()).get("text", "") or None
        return None
