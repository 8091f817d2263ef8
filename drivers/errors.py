"""Typed device errors. Every error names the device it came from."""

from __future__ import annotations


class DeviceError(Exception):
    """A device failed; ``device`` names it (e.g. ``"gantry.x"``, ``"plc"``)."""

    def __init__(self, device: str, message: str) -> None:
        super().__init__(f"{device}: {message}")
        self.device = device
        self.message = message


class DeviceTimeout(DeviceError):
    """A device did not answer or finish within its timeout."""


class DeviceFault(DeviceError):
    """A device reported a fault (alarm, EMCY, following error, ...)."""


class DeviceLost(DeviceError):
    """Communication with a device was lost (silent node, closed port)."""


class DeviceRefused(DeviceError):
    """A device refused a command (out of range, not homed, e-stopped)."""


class DeviceLatched(DeviceRefused):
    """A motion request refused because the device's stop is latched
    (``drivers.latch``): nothing was sent; a reset must release it first."""
