"""The runtime: config loading, the device protocols drivers implement, the asyncio Supervisor
that runs the 50 Hz tick, the Zenoh bus with its security, and systemd notification."""
