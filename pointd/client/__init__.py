"""pointd.client: the bus's public API in Python (docs/bus.md), sync and async.

    with Client.from_config("config/sim.toml") as c:        # or Client(connect=..., user=...)
        print(c.nodes())                                      # daemons alive (liveliness)
        c.on_state(lambda s: print(s.t, s.robots["sim1"].position))
        reply = c.command("estop", deadline_s=2.0)            # the daemon's own answer

`Client` opens a Zenoh client-mode session the way the security config says (the local socket,
TLS with a client certificate, and/or a username and password: pointd.runtime.security); it
decodes state and events into the typed records of `pointd.client.types`, checks each
message's schema major version and each sample's signature. `AsyncClient` wraps the same calls
for asyncio. A command returns the reply the daemon sent (`Reply.ok` is the daemon's, never
assumed); `command_every` sends one (an estop) to every daemon at once. Errors are
`ClientError`s with a one-line message and a systemctl-like `status`/`exit_code`: nothing
listening or no daemon alive is `NotRunning` (3), no reply by the deadline `NoAnswer`, a socket,
certificate or login refused `Refused`, several daemons and none picked `SeveralNodes` (4).
pointctl is built on it.
"""

from pointd.client.session import (
    AsyncClient,
    Client,
    ClientError,
    NoAnswer,
    NotRunning,
    Refused,
    SeveralNodes,
    Subscription,
    TooLarge,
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
    "Refused",
    "Reply",
    "RobotState",
    "SeveralNodes",
    "State",
    "Subscription",
    "TooLarge",
    "UserState",
]
