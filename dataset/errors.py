"""Exceptions shared by every layer.

Each error carries the exit status the CLI should use: 2 for bad input (a wrong argument, a file
that is not what it claims to be), 1 for a failure of the work itself (a device lost mid-run).
Messages say what was wrong and what to do about it, in one line.
"""

from __future__ import annotations


class GripforceError(Exception):
    """Root of all gripforce errors. ``exit_code`` is what ``rig`` exits with."""

    exit_code = 1


class UsageError(GripforceError, ValueError):
    """Bad input from the user: an argument out of range, a missing file, a wrong combination."""

    exit_code = 2


class ChoiceError(UsageError):
    """A setting outside its choices. ``field`` names the setting (a config field such as
    ``kalman_input``), ``allowed`` its choices and ``got`` the values refused, so that a
    command line can name its own flag for it."""

    def __init__(self, field: str, allowed: tuple[str, ...], got: list[str]) -> None:
        self.field, self.allowed, self.got = field, tuple(allowed), list(got)
        super().__init__(
            f"{field} takes {', '.join(self.allowed)}, got {', '.join(map(repr, self.got))}"
        )


def check_choice(field: str, values: tuple[str, ...], allowed: tuple[str, ...]) -> None:
    """Raise :class:`ChoiceError` for the ``values`` of ``field`` that are not ``allowed``."""
    bad = [v for v in values if v not in allowed]
    if bad:
        raise ChoiceError(field, tuple(allowed), bad)


class FormatError(GripforceError, ValueError):
    """A file is not the gripforce format it should be (wrong schema, version, missing fields)."""

    exit_code = 2


class CalibrationError(GripforceError, ValueError):
    """Calibration data cannot give a trustworthy curve (too few loads, non-monotone, ...)."""

    exit_code = 2


class SyncError(GripforceError, ValueError):
    """The LED sync between a video and a recording could not be established."""

    exit_code = 2
