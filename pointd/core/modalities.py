"""The thesis's other ways in, beside pointing and buttons: spoken commands (5.1.1), pointing
at things (7.2), the laser dot (6.2), frames without localization from motion (4.1, 4.3),
fiducial markers (4.2) and a walking user (4.5).

`Modalities` is what the engine facade holds for them: it sees every tick after the
interaction flows, may take a button press first, and answers the `say` command. Each
modality keeps its own state in its own module; this only wires them. Pure.
"""

from __future__ import annotations

from pointd.core.frame_flows import FrameFlows
from pointd.core.frames import Frame
from pointd.core.interaction import Effects, Interaction, UserPhase
from pointd.core.laser import LaserFlow
from pointd.core.marker_flow import MarkersFlow
from pointd.core.settings import EngineConfig
from pointd.core.speech import parse
from pointd.core.things import ThingsFlow
from pointd.core.voice import VoiceFlow
from pointd.core.walking import UserMotion


class Modalities:
    """Voice commands, things and laser turrets of one engine (see module docstring)."""

    def __init__(self, config: EngineConfig) -> None:
        self.config = config
        self.voice = VoiceFlow()
        self.things = ThingsFlow(config.things, config.things_config)
        self.laser = LaserFlow(config.turrets)
        self.frames = FrameFlows()
        self.walking = UserMotion()
        self.markers = MarkersFlow(config.markers)
        self._fx = Effects()  # what inputs between ticks caused (a things button press)

    def say(
        self, core: Interaction, fx: Effects, user: str, text: object, t: float, ago: float = 0.0
    ) -> dict:
        """Parse and carry out an utterance spoken `ago` s before `t`; raises
        speech.NotUnderstood or voice.Refused."""
        utt = parse(text)  # type: ignore[arg-type]  (parse refuses non-strings itself)
        return self.voice.execute(core, fx, user, utt, t, ago)

    def on_button(self, core: Interaction, user: str, pressed: bool, button: int, t: float) -> bool:
        """True if a modality took this button event (the flows then never see it).

        The things button, pressed by a user not busy with a robot while pointing at a thing,
        latches it; its release goes to the flows, which ignore a button they never saw.
        """
        if not pressed:
            return False
        if button == self.config.interaction.trigger_button and self.frames.on_trigger(
            core, self._fx, user, t
        ):
            return True
        button_ok = self.things.specs and button == self.config.things_config.button
        if not (button_ok and self._free(core, user, t)):
            return False
        return self.things.press(self._fx, user, core.users[user].ray, t)

    @staticmethod
    def _free(core: Interaction, user: str, t: float) -> bool:
        u = core.users[user]
        return u.phase in (UserPhase.IDLE, UserPhase.READY) and not core.is_stale(u, t)

    def on_user_pose(self, user: str, pose: Frame, t: float) -> None:
        """The user's pose T_wh in the world frame (a tracker, a phone's AR pose)."""
        self.frames.on_user_pose(user, pose, t)

    def on_marker(self, user: str, marker_id: int, r_cm: object, t_cm: object, t: float) -> None:
        """A wrist camera of `user` saw an ArUco marker at pose (R_cm, t_cm)."""
        self.markers.on_detection(user, marker_id, r_cm, t_cm, t)

    def on_thing_state(self, thing: str, on: bool, brightness: float | None, t: float) -> None:
        """A thing's device reports its state."""
        self.things.on_state(thing, on, brightness, t)

    def step(self, core: Interaction, fx: Effects, t: float) -> None:
        """One tick, after the interaction flows."""
        pending, self._fx = self._fx, Effects()
        fx.actions.extend(pending.actions)
        fx.events.extend(pending.events)
        self.walking.step(core, {u: p for u, (_t, p) in self.frames.user_poses.items()})
        self.frames.step(core, fx, t)
        self.markers.step(core, fx, t)
        self.voice.step(core, fx, t)
        if self.things.specs:
            for name, u in core.users.items():
                self.things.step_user(fx, name, u.ray, self._free(core, name, t), t)
        if self.laser.specs:
            rays = {n: (None if core.is_stale(u, t) else u.ray) for n, u in core.users.items()}
            self.laser.step(fx, rays, t)

    def snapshot(self) -> dict:
        """JSON-able state of the modalities."""
        return {
            "voice": self.voice.snapshot(),
            "things": self.things.snapshot(),
            "laser": self.laser.snapshot(),
            "frames": {**self.frames.snapshot(), "walked_m": dict(self.walking.walked_m)},
        }
