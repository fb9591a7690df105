"""Errors raised by device drivers. Messages name the device and the next thing to try."""

from __future__ import annotations


class HardwareError(RuntimeError):
    """Base class of every device error."""


class DeviceNotFound(HardwareError, ConnectionError):
    """The requested sensor or server is not there (the message lists what was found)."""


class DeviceDisconnected(HardwareError, ConnectionError):
    """A connected device went away (unplugged camera, Motive stopped answering)."""


class ReadTimeout(HardwareError, TimeoutError):
    """No new frame or sample arrived within the time-out."""


class FrozenStream(HardwareError):
    """The device keeps delivering the same frame: the stream is stuck."""


class UnknownRigidBody(HardwareError, KeyError):
    """A rigid body name is not in Motive's model definitions (the message lists the names)."""


class SpecError(ValueError):
    """A device spec string that names no known source, or whose address or options are malformed."""


class SensorSpecError(SpecError):
    """A sensor spec string that names no known source."""


class MocapSpecError(SpecError):
    """A mocap spec or address that cannot name a source (bad port, no host, unknown option)."""
