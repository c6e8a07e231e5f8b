"""`pointd sim`'s recording and live view: one Telemetry shared by the MCAP file and the
live server, fed by the simulated World's tapped engine plus the ground truth."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import IO, Any

from pointd.record.live import LiveView
from pointd.record.recorder import Recorder, TappedEngine
from pointd.record.telemetry import Telemetry, _jsonable, _vec


def scenario_record(sc: Any, seed: int, t: float) -> dict:
    """The /sim/scenario message: targets, order, landing spot and robots, which
    `pointd analyze` needs to segment a simulated session (plain or `--config`)."""
    return {
        "t": t,
        "name": sc.name,
        "description": sc.description,
        "targets": {x.name: list(x.position) for x in sc.targets},
        "order": list(sc.order),
        "landing_spot": _vec(sc.landing_spot),
        "follow": sc.follow,
        "seed": seed,
        "robots": [
            {"name": r.name, "start_h": list(r.start_h), "frame": list(r.frame), "known": r.known}
            for r in sc.robots
        ],
    }


class SimSession:
    """Records and/or serves `pointd sim`'s plain loop: taps the World's engine, adds truth.

    `record` (a path) writes an MCAP file; `live_port` serves the live view (sharing the
    recorder's channels when both are on). Use: build the World with
    `progress=session.tap_progress(progress)`, then `session.attach(world)`; call
    `session.after_step()` after every `world.step()`, and `session.finish(result)` at the end.
    """

    def __init__(
        self,
        scenario: object,
        seed: int,
        *,
        record: str | Path | IO[bytes] | None = None,
        live_port: int | None = None,
        metadata: Mapping[str, object] | None = None,
    ) -> None:
        meta = {"kind": "sim", "scenario": scenario.name, "seed": seed, **(metadata or {})}
        config = scenario.engine_config()
        self.recorder = None
        if record is not None:
            self.recorder = Recorder(record, engine_config=config, metadata=meta)
            self.telemetry: Telemetry = self.recorder
        else:
            self.telemetry = Telemetry(engine_config=config, metadata=meta)
        self.live = None
        if live_port is not None:
            self.live = LiveView(telemetry=self.telemetry, port=live_port)
        self.scenario = scenario
        self.seed = seed
        self.world: Any = None
        self.telemetry.scene.set_markers({t.name: t.position for t in scenario.targets})

    def tap_progress(self, progress: Callable[[str], None] | None) -> Callable[[str], None]:
        """A progress callback that also records each line on /sim/progress."""

        def tapped(line: str) -> None:
            t = self.world.t if self.world is not None else 0.0
            self.telemetry.log("/sim/progress", t, {"t": t, "text": line})
            if progress is not None:
                progress(line)

        return tapped

    def attach(self, world: object) -> None:
        """Route the world's engine through the telemetry and write the scenario record."""
        self.world = world
        world.engine = TappedEngine(world.engine, self.telemetry, clock=lambda: world.t)
        self.telemetry.log(
            "/sim/scenario", world.t, scenario_record(self.scenario, self.seed, world.t)
        )

    def after_step(self) -> None:
        """Record the robots' true positions at the step just taken."""
        w = self.world
        t = w.trace_t[-1] if w.trace_t else w.t
        for name, robot in w.robots.items():
            self.telemetry.on_truth(t, name, robot.true_position_h, robot.true_position)

    def finish(self, result: Mapping) -> None:
        """Record the final metrics, close the file and stop the live server."""
        if self.recorder is not None:
            self.recorder.finish(result)
        else:
            t = self.world.t if self.world is not None else 0.0
            self.telemetry.log("/sim/result", t, {**_jsonable(result), "t": t})
        if self.live is not None:
            self.live.close()
        self.telemetry.close()
