"""Errors raised by the hardware layer (ports, devices, firmware)."""

from __future__ import annotations

from dataset.errors import GripforceError, UsageError


class RigError(GripforceError):
    """Something went wrong talking to the rig."""


class RigConnectionError(RigError, ConnectionError):
    """The port could not be opened, or the device went away."""


class PortNotFoundError(RigConnectionError, UsageError):
    """The named port does not exist (bad input: exit 2)."""

    exit_code = 2


class RigTimeoutError(RigError, TimeoutError):
    """The device did not answer in time."""


class FirmwareMismatchError(RigError, UsageError):
    """The device runs firmware or a protocol version this host does not speak."""

    exit_code = 2


class DeviceError(RigError):
    """The device answered a command with an error frame."""

    def __init__(self, code: int, message: str, command: str = "") -> None:
        self.code = code
        self.device_message = message
        self.command = command
        where = f" to {command!r}" if command else ""
        super().__init__(f"device error {code}{where}: {message}")
