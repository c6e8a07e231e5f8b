"""Pure simulated person and robot models, and async device adapters around them.

`pointd.sim.person` and `pointd.sim.robot` are pure and stepped with explicit
timestamps; `pointd.sim.devices` wraps them as `ImuSource` / `Robot` devices.
"""
