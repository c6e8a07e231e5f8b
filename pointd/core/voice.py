"""Carrying out spoken commands (thesis 5.1.1) with the pointing ray of the moment.

`VoiceFlow` keeps, per user, the robots selected by "You!" / "Number K!" and, per robot, a
move asked for by "Go there!" / "Go D meters...": streamed through the robot's safety
filter (geofence, keep-out, speed) from the engine's tick until the robot is there, then
it hovers. Selection needs robots whose frame for the user is known (co-localized, ch. 5.1:
pointing selects by comparing the pointed direction with each robot's position). Refusals
raise `Refused` with a one-line reason; nothing half-happens. Pure: the time is an argument.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np

from pointd.core import feedback
from pointd.core.actions import Hover, RobotLed
from pointd.core.geometry import angle_between
from pointd.core.interaction import SELECTABLE, Effects, Interaction, RobotMode, RobotTrack
from pointd.core.speech import Utterance
from pointd.core.surfaces import GroundPlane

#: A move is done within this distance of its goal (m), or after its time allowance.
ARRIVE_TOL_M = 0.1


def _trailing_number(name: str) -> int | None:
    """The number a robot name ends with ("cf3" -> 3), or None."""
    m = re.search(r"(\d+)$", name)
    return None if m is None else int(m.group(1))


class Refused(ValueError):
    """A command that cannot be carried out now; the message says why and what to do."""


@dataclass
class Move:
    """A robot flying to `goal_h` (in the frame of `user`) on a spoken order."""

    user: str
    goal_h: np.ndarray
    deadline: float


@dataclass
class VoiceFlow:
    """Selections and spoken moves of every user of one engine."""

    selected: dict[str, list[str]] = field(default_factory=dict)
    moves: dict[str, Move] = field(default_factory=dict)

    # ----------------------------------------------------------------- commands

    def execute(
        self, core: Interaction, fx: Effects, user: str, utt: Utterance, t: float, ago: float = 0.0
    ) -> dict:
        """Carry out `utt`, spoken `ago` s before `t`, for `user` now; returns the reply, raises
        Refused.

        The pointing must be fresh when the words were spoken, not when the command runs: a
        recognizer hands its text over a few hundred ms after the speech, and a busy loop may
        run the command before the samples queued meanwhile.
        """
        u = core.users[user]
        if core.is_stale(u, t - ago) or u.ray is None:
            raise Refused(f"{utt.text!r}: no fresh pointing from {user}'s wearable")
        handler = getattr(self, f"_{utt.verb}")
        reply = handler(core, fx, user, utt, t)
        fx.event(t, "voice", user=user, verb=utt.verb, text=utt.text, **reply)
        return {"verb": utt.verb, **reply}

    def _candidates(self, core: Interaction, user: str) -> list[RobotTrack]:
        return [
            r for r in core.available(user) if r.mode in SELECTABLE and r.position_h(user) is not None
        ]

    def _select(self, core: Interaction, fx: Effects, user: str, utt: Utterance, t: float) -> dict:
        u = core.users[user]
        cands = self._candidates(core, user)
        if not cands:
            raise Refused("You!: no hovering robot with a known frame (localize or take off first)")
        angles = {
            r.name: math.degrees(angle_between(u.ray.direction, r.position_h(user) - u.ray.origin))
            for r in cands
        }
        pointed = min(cands, key=lambda r: angles[r.name])
        if angles[pointed.name] > core.ic.engage_cone_deg:
            raise Refused(
                f"You!: no robot within {core.ic.engage_cone_deg:.0f} deg of where you point "
                f"(nearest {pointed.name} at {angles[pointed.name]:.0f} deg)"
            )
        p0 = pointed.position_h(user)
        others = sorted(
            (r for r in cands if r is not pointed),
            key=lambda r: float(np.linalg.norm(r.position_h(user) - p0)),
        )
        if utt.count > len(others):
            raise Refused(
                f"{utt.text!r}: only {len(others)} other robot(s) available besides {pointed.name}"
            )
        chosen = [pointed.name] + [r.name for r in others[: utt.count]]
        return self._add(core, fx, user, chosen, t)

    def _number(self, core: Interaction, fx: Effects, user: str, utt: Utterance, t: float) -> dict:
        said = utt.robot or ""
        named = [n for n in core.robots if n.lower() == said.lower()]
        if not named and said.isdigit():
            named = [n for n in core.robots if _trailing_number(n) == int(said)]
        if len(named) != 1:
            how = "no robot" if not named else f"robots {', '.join(named)}"
            raise Refused(f"Number {said}!: {how} answer(s) to {said}")
        r = core.robots[named[0]]
        if r not in self._candidates(core, user):
            raise Refused(
                f"Number {said}!: {r.name} is {r.mode}"
                + ("" if r.position_h(user) is not None else " with no known frame for you")
            )
        return self._add(core, fx, user, [r.name], t)

    def _add(self, core: Interaction, fx: Effects, user: str, names: list[str], t: float) -> dict:
        sel = self.selected.setdefault(user, [])
        for n in names:
            for other, group in self.selected.items():  # one robot, one group
                if other != user and n in group:
                    group.remove(n)
            if n not in sel:
                sel.append(n)
            r = core.robots[n]
            led = feedback.robot_led("selected")
            r.led = led
            fx.act(RobotLed(n, led))
        return {"selected": list(sel)}

    def _group(self, core: Interaction, user: str, what: str) -> list[RobotTrack]:
        self._prune(core, None, user, 0.0)
        names = self.selected.get(user, [])
        if not names:
            raise Refused(f"{what}: nothing selected; point at a robot and say 'You!' first")
        return [core.robots[n] for n in names]

    def _ground_spot(self, core: Interaction, user: str, what: str) -> np.ndarray:
        u = core.users[user]
        spot = GroundPlane().intersect(u.ray)
        if spot is None:
            raise Refused(f"{what}: you point above the horizon; point at the floor")
        return spot

    def _go_there(self, core: Interaction, fx: Effects, user: str, utt: Utterance, t: float) -> dict:
        group = self._group(core, user, "Go there!")
        spot = self._ground_spot(core, user, "Go there!")
        pts = np.array([r.position_h(user) for r in group])
        shift = spot[:2] - pts[:, :2].mean(axis=0)  # the group's centre goes to the spot
        goals = {
            r.name: np.array([p[0] + shift[0], p[1] + shift[1], p[2]])
            for r, p in zip(group, pts, strict=True)
        }
        return self._start(core, fx, user, goals, t)

    def _go_distance(
        self, core: Interaction, fx: Effects, user: str, utt: Utterance, t: float
    ) -> dict:
        what = f"Go {utt.distance_m:g} meters in this direction!"
        group = self._group(core, user, what)
        d = core.users[user].ray.direction
        h = np.array([d[0], d[1]])
        if float(np.linalg.norm(h)) < 0.1:
            raise Refused(f"{what}: you point straight up or down; point along the floor")
        h = h / np.linalg.norm(h) * float(utt.distance_m)
        goals = {}
        for r in group:
            p = r.position_h(user)
            goals[r.name] = np.array([p[0] + h[0], p[1] + h[1], p[2]])
        return self._start(core, fx, user, goals, t)

    def _start(
        self, core: Interaction, fx: Effects, user: str, goals: dict[str, np.ndarray], t: float
    ) -> dict:
        speed = core.config.safety.max_speed
        out = {}
        for name, goal in goals.items():
            r = core.robots[name]
            p = r.position_h(user)
            dist = float(np.linalg.norm(goal - p))
            self.moves[name] = Move(user, goal, t + dist / speed + core.ic.land_approach_timeout_s)
            r.filter.reset(p, t)
            out[name] = [round(float(v), 3) for v in goal]
        return {"goals": out}

    def _land(self, core: Interaction, fx: Effects, user: str, utt: Utterance, t: float) -> dict:
        self._prune(core, fx, user, t)
        names = list(self.selected.get(user, []))
        u = core.users[user]
        if not names and u.robot is not None:
            names = [u.robot]
        if not names:
            raise Refused("Land!: nothing selected or engaged; say 'You!' first")
        for n in names:
            self.moves.pop(n, None)
            core.land_robot(fx, core.robots[n], t)
            core.robots[n].last_user = user
        self.selected.pop(user, None)
        return {"landing": names}

    def _stop(self, core: Interaction, fx: Effects, user: str, utt: Utterance, t: float) -> dict:
        u = core.users[user]
        held = []
        for n in self.selected.get(user, []):
            if self.moves.pop(n, None) is not None:
                core.hover(fx, core.robots[n], t)
                held.append(n)
        for n, m in list(self.moves.items()):
            if m.user == user:
                del self.moves[n]
                core.hover(fx, core.robots[n], t)
                held.append(n)
        if u.robot is not None:
            held.append(u.robot)
            core.release(fx, u, t, reason="stop")
        return {"holding": held}

    # ----------------------------------------------------------------- per tick

    def _prune(self, core: Interaction, fx: Effects | None, user: str | None, t: float) -> None:
        """Drop robots that left the hovering-on-their-own state from the selections."""
        for name, sel in self.selected.items():
            if user is not None and name != user:
                continue
            keep = [n for n in sel if core.robots[n].mode in SELECTABLE and core.robots[n].owner is None]
            sel[:] = keep

    def step(self, core: Interaction, fx: Effects, t: float) -> None:
        """Stream each spoken move one tick; finish it at the goal or its deadline."""
        self._prune(core, fx, None, t)
        for name, m in list(self.moves.items()):
            r = core.robots[name]
            if r.mode != RobotMode.AUTONOMOUS or r.owner is not None or m.user not in r.frames:
                del self.moves[name]  # someone or something else took the robot
                fx.event(t, "move_cancelled", robot=name, state=str(r.mode))
                continue
            p = r.position_h(m.user)
            err = float(np.linalg.norm(p - m.goal_h))
            if err <= ARRIVE_TOL_M or t > m.deadline:
                del self.moves[name]
                fx.act(Hover(name))
                r.filter.reset()
                fx.event(t, "arrived", robot=name, error_m=err, timed_out=err > ARRIVE_TOL_M)
                continue
            core._send(fx, r, m.user, m.goal_h, t)

    def snapshot(self) -> dict:
        """JSON-able selections and moves."""
        return {
            "selected": {u: list(s) for u, s in self.selected.items() if s},
            "moves": {n: {"user": m.user, "goal": [float(v) for v in m.goal_h]} for n, m in self.moves.items()},
        }
