"""Errors of the hardware part; each subclasses an error of :mod:`dma_opt.errors`."""

from __future__ import annotations

from dma_opt.errors import ConfigError, DmaOptError, PatternError

__all__ = [
    "DeviceFault",
    "EmergencyStopLatched",
    "FrameError",
    "LinkError",
    "MotorUnitFailed",
    "ScheduleError",
    "ScheduleFileError",
    "WiringError",
]


class ScheduleError(PatternError):
    """A schedule breaks a rule (names the step and the rule), or is for another actuator."""


class ScheduleFileError(ScheduleError):
    """A schedule file is malformed, or its content does not match its checksum."""


class WiringError(ConfigError):
    """A wiring file is malformed: an unknown key, two motor units on one line, one unmapped."""


class FrameError(DmaOptError, ValueError):
    """Bytes that are not a valid frame of the wire protocol (bad COBS, CRC, length, type)."""


class LinkError(DmaOptError, RuntimeError):
    """The link to a device failed: port missing or busy, a missed acknowledgement, a lost link."""


class DeviceFault(DmaOptError, RuntimeError):
    """The device reported a fault (watchdog trip, failed motor unit) or refused a command."""


class EmergencyStopLatched(DmaOptError, RuntimeError):
    """An emergency stop is latched; nothing is energised until it is explicitly reset."""


class MotorUnitFailed(DeviceFault):
    """The device refused a state because it names a motor unit that failed during the run.

    Not a safety fault: the executor moves the counts onto the healthy motor units and writes
    again (the device already holds the failed one off).

    Parameters
    ----------
    message : str
        What was refused, naming the motor unit.
    units : tuple of (int, int, int)
        The failed motor units named by the refused state (chain, unit, motor unit).
    """

    def __init__(self, message: str, units: tuple[tuple[int, int, int], ...]) -> None:
        super().__init__(message)
        self.units = tuple(units)
