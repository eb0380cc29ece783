"""The error taxonomy: everything emobot raises on purpose derives from :class:`EmobotError`."""

from __future__ import annotations


class EmobotError(Exception):
    """Base of all emobot errors. The CLI prints its message without a traceback."""

    exit_code = 1


class UserInputError(EmobotError):
    """A mistake in something the user gave us (a file, an option, a value)."""

    exit_code = 2


class ConfigError(UserInputError):
    """The configuration is invalid. The message names the file, the key path and the problem."""


class PluginError(UserInputError):
    """A configured plugin cannot be found or refuses its configuration."""


class RecordingError(UserInputError):
    """A recording cannot be read (missing, wrong schema version, no header)."""


class DeviceUnavailable(EmobotError):
    """An expected device fault: the driver retries with backoff and reports ``DriverStatus``."""


class QueueFull(EmobotError):
    """A subscription with ``overflow='never'`` had no room: a loss that must not go unnoticed."""
