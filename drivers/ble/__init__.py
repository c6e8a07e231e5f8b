"""Bluetooth LE wearables over bleak: the shared IMU source (base), the bumble backend for
emulated peripherals, and one module per device protocol (metawear, myo)."""
