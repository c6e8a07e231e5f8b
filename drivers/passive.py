"""A base for daemon observers that only start something and carry actions or inputs: the
tick-by-tick observer hooks do nothing (pointd.runtime.daemon.Observer)."""

from __future__ import annotations

from typing import Any


class PassiveObserver:
    """Observer hooks that ignore inputs, ticks and events; subclasses add `start`/`close`."""

    def on_input(self, t: float, kind: str, name: str, obj: object) -> None:
        """Not used."""

    def on_tick(self, t: float, snapshot: Any, actions: Any) -> None:
        """Not used: actions reach their carrier through the supervisor's dispatch."""

    def on_events(self, events: Any) -> None:
        """Not used."""
