"""The thesis's other ways in, beside pointing and buttons: spoken commands (5.1.1).

`Modalities` is what the engine facade holds for them: it sees every tick after the
interaction flows, may take a button press first, and answers the `say` command. Each
modality keeps its own state in its own module; this only wires them. Pure.
"""

from __future__ import annotations

from pointd.core.interaction import Effects, Interaction
from pointd.core.settings import EngineConfig
from pointd.core.speech import parse
from pointd.core.voice import VoiceFlow


class Modalities:
    """Voice commands of one engine (see module docstring)."""

    def __init__(self, config: EngineConfig) -> None:
        self.config = config
        self.voice = VoiceFlow()

    def say(self, core: Interaction, fx: Effects, user: str, text: object, t: float) -> dict:
        """Parse and carry out an utterance; raises speech.NotUnderstood or voice.Refused."""
        utt = parse(text)  # type: ignore[arg-type]  (parse refuses non-strings itself)
        return self.voice.execute(core, fx, user, utt, t)

    def on_button(self, core: Interaction, user: str, pressed: bool, button: int, t: float) -> bool:
        """True if a modality took this button event (the flows then never see it)."""
        return False

    def step(self, core: Interaction, fx: Effects, t: float) -> None:
        """One tick, after the interaction flows."""
        self.voice.step(core, fx, t)

    def snapshot(self) -> dict:
        """JSON-able state of the modalities."""
        return {"voice": self.voice.snapshot()}
