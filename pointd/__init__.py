"""pointd: command drones by pointing at where they should go.

The package is layered; each layer imports only the ones below it (tests/test_layers.py):

- `pointd.core`: the pure, synchronous library: pointing model, surfaces, localization,
  interaction flows, the Engine. No I/O, no clock: import it without the daemon.
- `pointd.runtime`: the asyncio daemon: config, device protocols, Supervisor, Zenoh bus.
- `drivers` (a sibling package): one module per device protocol, behind pointd.runtime.devices.
- `pointd.record`: observers of a run: MCAP recording, replay, live view, analysis, reports.
- `pointd.sim`: simulated people and robots, scenarios, the `pointd sim` runner.
- `pointd.cli`: the `pointd` and `pointctl` commands.
"""
