"""One line for a Bluetooth failure: what is missing and what to do (`pointd scan`, retries).

bleak reaches BlueZ over the D-Bus system bus: no bus socket is a `FileNotFoundError`
(`[Errno 2] No such file or directory`), no adapter a `BleakError("No Bluetooth adapters
found.")`, a powered-off adapter `org.bluez.Error.NotReady`; bumble's USB transport raises
libusb errors (usb1's `USBError...`), its TCP/serial transports plain `OSError`s.
"""

from __future__ import annotations


def ble_problem(exc: BaseException, transport: str | None = "bluez") -> str:
    """A one-line reason for `exc` met on `transport`, with the fix a user can try."""
    text = str(exc) or type(exc).__name__
    via = transport or "bluez"
    if type(exc).__name__.startswith("USBError") or "LIBUSB_ERROR" in text:
        return (
            f"USB Bluetooth dongle ({via}): {text}; is it plugged in (lsusb) and may this user "
            "open it (udev rule, see systemd/)? bluez's own driver must not hold it"
        )
    if via == "bluez":
        if isinstance(exc, FileNotFoundError | ConnectionRefusedError):
            return (
                "no Bluetooth service: the D-Bus system bus or BlueZ is not running "
                "(start it: sudo systemctl start bluetooth); or use a USB dongle with "
                "transport bumble:usb:0"
            )
        low = text.lower()
        if "no bluetooth adapters" in low or "adapter" in low and "not found" in low:
            return "no Bluetooth adapter found: plug one in (bluetoothctl list shows them)"
        if "notready" in low or "not ready" in low or "powered" in low:
            return f"the Bluetooth adapter is off ({text}): bluetoothctl power on"
        if "permission" in low or "not authorized" in low or "accessdenied" in low:
            return f"Bluetooth refused access ({text}): run as a user in the bluetooth group"
    elif isinstance(exc, OSError) and not isinstance(exc, TimeoutError):
        return f"Bluetooth transport {via}: {exc.strerror or text}; is it there and reachable?"
    return text
