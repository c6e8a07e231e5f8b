"""Device drivers: one module per family, each a thin async adapter.

A driver module exposes a factory used by the runtime, looked up by `kind`:
`create_imu(cfg: dict, **kw) -> ImuSource` for wearables and
`create_robot(cfg: dict, **kw) -> Robot` for vehicles, where `cfg` is the
device's validated TOML table. Drivers import the core's types, never the
runtime, and never their test emulators.
"""
