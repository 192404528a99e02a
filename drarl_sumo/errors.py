"""The project's exception types.

Every error caused by bad input is a :class:`DrarlError`; its message names the field and
the offending value, so the CLI can print it as one line and exit 2.
"""


class DrarlError(Exception):
    """Base class of every error the project raises on purpose."""


class CaseFormatError(DrarlError):
    """A disengagement case (in memory or as MCAP bytes) is malformed."""


class ConfigError(DrarlError):
    """A configuration value or a command-line argument is invalid."""


class SimError(DrarlError):
    """The SUMO simulation cannot do what was asked (bad net, second session, lost object)."""
