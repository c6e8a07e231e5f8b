"""The live 3D view: foxglove-sdk's WebSocket server on loopback, off by default.

`LiveView` is a daemon Observer. It serves the same channels as the MCAP recording (see
pointd.record.recorder for the topics): given the daemon's `Recorder` it shares that recorder's
foxglove Context, so every message is built once and goes to both the file and the
viewers; alone it owns a `Telemetry` of its own. Open Foxglove or Lichtblick, connect to
ws://127.0.0.1:<port> (clients speaking `foxglove.sdk.v1` and `foxglove.websocket.v1` both
connect, through pointd.record.wsproxy) and load the layout `pointd layout` writes.

Settings (`pointd run --live`, or a `[live]` table once the config accepts it):
`host` (default 127.0.0.1), `port` (default 8765; 0 picks a free one), `scene_hz` (10).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence

from pointd.core.actions import Action
from pointd.core.engine import EngineConfig, Event
from pointd.record.telemetry import DEFAULT_SCENE_HZ, Telemetry
from pointd.record.wsproxy import PortTaken, SubprotocolRelay
from pointd.runtime.config import DEFAULT_PORT, LiveSettings  # noqa: F401  (re-exported)

log = logging.getLogger(__name__)


class LiveViewError(RuntimeError):
    """The live view cannot start; the message is one line saying why and what to do."""


class LiveView:
    """Serves the daemon's channels to Foxglove over WebSocket (an Observer).

    `telemetry`: share an existing Telemetry/Recorder (it does the logging; this only adds
    the server). Without it the view logs through its own Telemetry (`scene_process`: see
    Telemetry).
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
        scene_process: bool = False,
    ) -> None:
        import foxglove

        self.owns = telemetry is None
        self.telemetry = (
            telemetry
            if telemetry is not None
            else Telemetry(
                engine_config=engine_config, scene_hz=scene_hz, metadata={"kind": "live"},
                scene_process=scene_process,
            )  # fmt: skip
        )
        if not self.owns and hasattr(self.telemetry, "shared"):
            self.telemetry.shared = True  # keep serving even if the recording fails
        # The SDK's server stays on a private loopback port; the relay in front of it takes
        # both subprotocol names (pointd.record.wsproxy) on the address the user asked for.
        self.server = foxglove.start_server(
            name=name, host="127.0.0.1", port=0, context=self.telemetry.context
        )
        try:
            self.relay = SubprotocolRelay(host, port, int(self.server.port))
        except OSError as exc:
            self.server.stop()
            if isinstance(exc, PortTaken):
                raise LiveViewError(
                    f"port {port} on {host} is taken (another live view or a Foxglove "
                    "bridge?): choose another with --port or [live] port"
                ) from None
            raise LiveViewError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
        self.host = host
        log.info("live view on %s (open it in Foxglove or Lichtblick)", self.url)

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
            scene_process=True,  # the daemon's: the scene off its loop
        )

    @property
    def port(self) -> int:
        """The port actually bound (useful with port 0)."""
        return int(self.relay.port)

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
            self.relay.close()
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
