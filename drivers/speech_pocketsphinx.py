"""Offline recognition of spoken commands (thesis 5.1.1) with PocketSphinx, from a microphone.

PocketSphinx (CMU, BSD-style licence) ships a US English acoustic model and dictionary inside
its Python package, so unlike Vosk it needs no model download. The decoder searches a JSGF
grammar built from the command grammar's phrases (pointd.core.speech, with an optional leading
wake word and a trailing "please"), so it only ever hears a phrase the command parser accepts.
Utterances are cut by PocketSphinx's own endpointer (WebRTC-style voice activity detection,
`Endpointer`: an utterance ends after about 0.3 s that is mostly non-speech), and each one
becomes the `say` command for the configured user (drivers.speech_listener).

A grammar search has no "anything else" word as Vosk's "[unk]": chatter that sounds like a
command can be heard as one, so `restrict = false` switches to the bundled general language
model, whose output the command parser then refuses unless it is a command.

API used (pocketsphinx 5, cmusphinx/pocketsphinx `cython/pocketsphinx/__init__.py` and
`_pocketsphinx.pyx`): `Decoder(lm=None, samprate=...)`, `add_jsgf_string`, `activate_search`,
`start_utt`/`process_raw`/`end_utt`/`hyp`; `Endpointer(sample_rate=...)` with `frame_bytes`,
`process`, `in_speech` (a frame out while in speech; `in_speech` turns false on the frame
that ends an utterance, as `cython/test/endpointer_test.py` shows). Needs the `speech` extra (``pip install 'pointd[speech]'``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivers.speech_listener import Listener, grammar_phrases, import_extra
from pointd.core.speech import WAKE_WORDS

MISSING = (
    "offline speech with pocketsphinx needs the 'speech' extra: pip install 'pointd[speech]' "
    "(pocketsphinx and sounddevice)"
)
SAMPLERATE = 16000  # the bundled en-us acoustic model's rate


def jsgf() -> str:
    """The command grammar as JSGF: [wake word] phrase [please]."""
    phrases = [p for p in grammar_phrases() if p != "[unk]" and p not in WAKE_WORDS]
    return (
        "#JSGF V1.0;\ngrammar pointd;\n"
        f"public <command> = [<wake>] ( {' | '.join(phrases)} ) [please];\n"
        f"<wake> = {' | '.join(sorted(WAKE_WORDS))};\n"
    )


@dataclass
class SphinxRecognizer:
    """A decoder, its endpointer, and the audio not yet a whole endpointer frame."""

    decoder: Any
    endpointer: Any
    pending: bytearray = field(default_factory=bytearray)


class SphinxListener(Listener):
    """Microphone (or fed PCM) -> endpointer -> PocketSphinx -> `say` commands."""

    missing = MISSING
    engine = "pocketsphinx"

    def __init__(
        self,
        model: str | None = None,
        *,
        user: str | None = None,
        device: str | int | None = None,
        samplerate: int = SAMPLERATE,
        restrict: bool = True,
        microphone: bool = True,
    ) -> None:
        self.ps = import_extra("pocketsphinx", MISSING)
        if samplerate != SAMPLERATE:
            raise ValueError(
                f"speech.samplerate: pocketsphinx's model needs {SAMPLERATE}, got {samplerate}"
            )
        if model is not None and not Path(model, "mdef").is_file():
            raise ValueError(f"speech.model: no PocketSphinx acoustic model (mdef) at {model}")
        super().__init__(user=user, device=device, samplerate=samplerate, microphone=microphone)
        self.model, self.restrict = model, restrict

    def recognizer(self) -> SphinxRecognizer:
        """A decoder over the bundled (or configured) model, searching the command grammar."""
        self.ps.set_loglevel("FATAL")  # its INFO lines would flood the daemon's log
        kw: dict[str, Any] = {"samprate": self.samplerate}
        if self.model is not None:
            kw["hmm"] = self.model
        if self.restrict:
            kw["lm"] = None
        decoder = self.ps.Decoder(**kw)
        if self.restrict:
            decoder.add_jsgf_string("pointd", jsgf())
            decoder.activate_search("pointd")
        return SphinxRecognizer(decoder, self.ps.Endpointer(sample_rate=self.samplerate))

    def accept(self, rec: SphinxRecognizer, pcm: bytes) -> str | None:
        """The decoded text when the endpointer ends an utterance within this block."""
        rec.pending.extend(pcm)
        n, text = rec.endpointer.frame_bytes, None
        while len(rec.pending) >= n:
            frame = bytes(rec.pending[:n])
            del rec.pending[:n]
            was_speech = rec.endpointer.in_speech
            speech = rec.endpointer.process(frame)
            if speech is None:
                continue
            if not was_speech:
                rec.decoder.start_utt()
            rec.decoder.process_raw(speech)
            if not rec.endpointer.in_speech:
                rec.decoder.end_utt()
                hyp = rec.decoder.hyp()
                text = (hyp.hypstr if hyp is not None else "") or text
        return text
