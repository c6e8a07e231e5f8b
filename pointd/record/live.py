"""The live 3D view: foxglove-sdk's WebSocket server on loopback, off by default.

`LiveView` is a daemon Observer. It serves the same channels as the MCAP recording (see
pointd.record.recorder for the topics): given the daemon's `Recorder` it shares that recorder's
foxglove Context, so every message is built once and goes to both the file and the
viewers; alone it owns a `Telemetry` of its own. Open Foxglove, connect to
ws://127.0.0.1:<port> and load config/foxglove-layout.json.

Settings (`pointd run --live`, or a `[live]` table once the config accepts it):
`host` (default 127.0.0.1), `port` (default 8765; 0 picks a free one), `scene_hz` (10).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence

from pointd.core.actions import Action
from pointd.core.engine import EngineConfig, Event
from pointd.record.telemetry import DEFAULT_SCENE_HZ, Telemetry
from pointd.runtime.config import DEFAULT_PORT, LiveSettings  # noqa: F401  (re-exported)

log = logging.getLogger(__name__)

class LiveView:
    """Serves the daemon's channels to Foxglove over WebSocket (an Observer).

    `telemetry`: share an existing Telemetry/Recorder (it does the logging; this only adds
    the server). Without it the view logs through its own Telemetry.
    """

    def __init__(
        self,
        *,
        telemetry: Telemetry | None = None,
        engine_config: EngineConfig | None = None,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        scene_hz: float = DEFAULT_SCENE_HZ,
        name: str = "pointd",
    ) -> None:
        import foxglove

        self.owns = telemetry is None
        self.telemetry = (
            telemetry
            if telemetry is not None
            else Telemetry(
                engine_config=engine_config, scene_hz=scene_hz, metadata={"kind": "live"}
            )
        )
        if not self.owns and hasattr(self.telemetry, "shared"):
            self.telemetry.shared = True  # keep serving even if the recording fails
        self.server = foxglove.start_server(
            name=name, host=host, port=port, context=self.telemetry.context
        )
        self.host = host
        log.info("live view on ws://%s:%d (open it in Foxglove)", host, self.port)

    @classmethod
    def from_settings(
        cls,
        settings: LiveSettings,
        *,
        telemetry: Telemetry | None = None,
        engine_config: EngineConfig | None = None,
    ) -> LiveView:
        """A LiveView for validated settings."""
        return cls(
            telemetry=telemetry,
            engine_config=engine_config,
            host=settings.host,
            port=settings.port,
            scene_hz=settings.scene_hz,
        )

    @property
    def port(self) -> int:
        """The port actually bound (useful with port 0)."""
        return int(self.server.port)

    @property
    def url(self) -> str:
        """The ws:// URL to connect Foxglove to."""
        return f"ws://{self.host}:{self.port}"

    def start(self, supervisor: object) -> None:
        """Hand the supervisor to the own Telemetry (engine config for the scene)."""
        if self.owns:
            self.telemetry.start(supervisor)

    def on_input(self, t: float, kind: str, name: str, obj: object) -> None:
        """See Telemetry.on_input (only when this view owns its Telemetry)."""
        if self.owns:
            self.telemetry.on_input(t, kind, name, obj)

    def on_tick(self, t: float, snapshot: Callable[[], dict], actions: Sequence[Action]) -> None:
        """See Telemetry.on_tick (only when this view owns its Telemetry)."""
        if self.owns:
            self.telemetry.on_tick(t, snapshot, actions)

    def on_command(self, t: float, name: str, args: Mapping) -> None:
        """See Telemetry.on_command (only when this view owns its Telemetry)."""
        if self.owns:
            self.telemetry.on_command(t, name, args)

    def on_events(self, events: Sequence[Event]) -> None:
        """See Telemetry.on_events (only when this view owns its Telemetry)."""
        if self.owns:
            self.telemetry.on_events(events)

    def close(self) -> None:
        """Stop the server (and the own Telemetry)."""
        try:
            self.server.stop()
        except Exception:  # noqa: BLE001 - stopping must never fail the shutdown
            log.debug("stopping the live server", exc_info=True)
        if self.owns:
            self.telemetry.close()


def live_observer(
    config: object, recorder: Telemetry | None, *, port: int | None = None
) -> LiveView:
    """The live view for a daemon Config (its `[live]` table), sharing `recorder` if given."""
    settings = LiveSettings.from_config(config)
    if port is not None:
        settings = LiveSettings(True, settings.host, port, settings.scene_hz)
    return LiveView.from_settings(
        settings, telemetry=recorder, engine_config=getattr(config, "engine", None)
    )
