"""The `calibrate` scenario's participant: body calibration end to end, then a restart.

The person (a body unlike the configured default) takes the robot off, presses the calibrate
button (InteractionConfig.calibrate_button, the gesture `pointctl calibrate USER` stands for)
and follows the robot with the arm while it visits its calibration positions. The accepted
calibration is stored the way the daemon stores it (pointd.runtime.calibrations, in a temporary
state directory), the engine is replaced by a new one built from the stored file (a restart:
the same `apply_stored` that `load_config` uses), and a second calibration run measures the
restored model's mean angle on the same kind of positions before any new fit. Completed when
that restored mean angle is below the first run's "before".

Kept free of pointd.sim.scenarios (which registers it) so the two do not import each other.
"""

from __future__ import annotations

import shutil
import tempfile
from dataclasses import replace
from pathlib import Path

from pointd.core.engine import Engine
from pointd.runtime import calibrations

CAL_BUTTON = 1


class CalibrateParticipant:
    """Scripted participant of the `calibrate` scenario (see the module docstring)."""

    def __init__(self, world: object) -> None:
        self.w = world
        self.done = False
        self.failed: str | None = None
        self.phase = "start"
        self.phase_t = 0.0
        self.runs: list[dict] = []
        self.stored: str | None = None
        self._dir: Path | None = None

    def goto(self, phase: str) -> None:
        """Enter a new script phase."""
        self.phase, self.phase_t = phase, self.w.t

    def since(self) -> float:
        """Seconds in the current script phase."""
        return self.w.t - self.phase_t

    def _robot(self) -> str:
        return self.w.scenario.robots[0].name

    def update(self) -> None:
        """Take off, calibrate, store, restart, measure again."""
        w = self.w
        robot = self._robot()
        if self.phase == "start":
            w.watch = robot
            w.person.follow()
            w.person.press(w.t + 0.5)
            w.say("press: the robot takes off; the arm follows it")
            self.goto("taking_off")
        elif self.phase in ("taking_off", "restarted"):
            if w.state(robot) == "autonomous" and self.since() > 1.5:
                w.person.press(w.t + 0.2, button=CAL_BUTTON)
                w.say("calibrate button: the robot visits its calibration positions")
                self.goto("calibrating")
        elif self.phase == "calibrating":
            for e in w.new_events:
                if e.kind not in ("body_calibrated", "refused"):
                    continue
                cal = e.data.get("calibration")
                if cal is None:
                    self.failed = str(e.data.get("reason"))
                    self.done = True
                    return
                self.runs.append({"accepted": e.kind == "body_calibrated", **cal})
                w.say(
                    f"{'calibrated' if e.kind == 'body_calibrated' else 'fit refused'}: mean "
                    f"angle {cal['before_deg']:.1f} deg before, {cal['after_deg']:.1f} after, "
                    f"{cal['held_out_deg']:.1f} on held-out positions"
                )
                self._after_run(e.kind == "body_calibrated")
                return

    def _after_run(self, accepted: bool) -> None:
        w = self.w
        if len(self.runs) >= 2:
            self.done = True
            first, restored = self.runs[0]["before_deg"], self.runs[1]["before_deg"]
            if not restored < first:
                self.failed = f"restored model {restored:.1f} deg, not below {first:.1f} deg"
            return
        if not accepted:
            self.failed = "the first calibration was refused"
            self.done = True
            return
        if not hasattr(w, "dispatch"):  # configured devices: no restart inside one run
            self.done = True
            return
        self._dir = Path(tempfile.mkdtemp(prefix="pointd-cal-"))
        user = w.user
        self.stored = str(calibrations.save(self._dir, user, self.runs[0]))
        config = w.engine.config
        users, done = calibrations.apply_stored(config.users, self._dir)
        w.engine = Engine(replace(config, users=users))
        w.say(f"stored and restarted: the new engine loaded the calibration of {', '.join(done)}")
        self.goto("restarted")

    def result(self) -> dict:
        """Before / after / restored mean angles (deg)."""
        if self._dir is not None:
            shutil.rmtree(self._dir, ignore_errors=True)
        out: dict = {"calibration_runs": self.runs}
        if self.runs:
            out["before_deg"] = self.runs[0]["before_deg"]
            out["after_deg"] = self.runs[0]["after_deg"]
            out["held_out_deg"] = self.runs[0]["held_out_deg"]
        if len(self.runs) > 1:
            out["restored_deg"] = self.runs[1]["before_deg"]
        return out
