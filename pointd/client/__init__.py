"""pointd.client: the bus's public API in Python (docs/bus.md), sync and async.

    with Client.from_config("config/sim.toml") as c:        # or Client(connect=..., user=...)
        print(c.nodes())                                      # daemons alive (liveliness)
        c.on_state(lambda s: print(s.t, s.robots["sim1"].position))
        reply = c.command("estop", deadline_s=2.0)            # the daemon's own answer

`Client` opens a Zenoh client-mode session the way the security config says (the local socket,
TLS with a client certificate, and/or a username and password: pointd.runtime.security); it
decodes state and events into the typed records of `pointd.client.types` and checks each
message's schema major version. `AsyncClient` wraps the same calls for asyncio. A command
returns the reply the daemon sent (`Reply.ok` is the daemon's, never assumed); no reply by the
deadline raises `NoAnswer`, nothing listening raises `NotRunning`.
"""

from pointd.client.session import (
    AsyncClient,
    Client,
    ClientError,
    NoAnswer,
    NotRunning,
    Subscription,
)
from pointd.client.types import Event, Localization, Reply, RobotState, State, UserState

__all__ = [
    "AsyncClient",
    "Client",
    "ClientError",
    "Event",
    "Localization",
    "NoAnswer",
    "NotRunning",
    "Reply",
    "RobotState",
    "State",
    "Subscription",
    "UserState",
]
