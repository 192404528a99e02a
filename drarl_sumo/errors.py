"""The project's exception types, and the one integer check every config shares.

Every error caused by bad input is a :class:`DrarlError`; its message names the field and
the offending value, so the CLI can print it as one line and exit 2.
"""

import operator
from typing import Any


class DrarlError(Exception):
    """Base class of every error the project raises on purpose."""


class CaseFormatError(DrarlError):
    """A disengagement case (in memory or as MCAP bytes) is malformed."""


class ConfigError(DrarlError):
    """A configuration value or a command-line argument is invalid."""


class ReasonFormatError(CaseFormatError):
    """A reason record (a ``drarl reason --json`` line, or the service's reason JSON) is malformed."""


class SimError(DrarlError):
    """The SUMO simulation cannot do what was asked (bad net, second session, lost object)."""


def int_at_least(label: str, value: Any, minimum: int) -> int:
    """``value`` as an int >= ``minimum`` (numpy integers welcome; bools, floats and strings not).

    Raises:
        ConfigError: ``"{label} = {value!r} (must be an integer >= {minimum})"``.
    """
    try:
        if isinstance(value, bool) or type(value).__name__ == "bool_":
            raise TypeError
        out = operator.index(value)
    except TypeError:
        raise ConfigError(f"{label} = {value!r} (must be an integer >= {minimum})") from None
    if out < minimum:
        raise ConfigError(f"{label} = {value!r} (must be an integer >= {minimum})")
    return out
