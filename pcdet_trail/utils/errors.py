"""The project's user errors: one base class, `PcdetTrailError`, that the command lines turn into one line
(`<prog>: error: <message>`) and exit status 1. Anything else (a shape bug inside an op, a bare `ValueError`)
keeps its traceback.

Each class also derives from the built-in type such code raised before (`ValueError`, `KeyError`,
`FileNotFoundError`, `RuntimeError`), so `except ValueError` around a call keeps working.
"""
from __future__ import annotations


class PcdetTrailError(Exception):
    """A mistake of the user (a file, a cfg key, a command-line argument); the message names it and says what
    was expected."""


class ConfigError(PcdetTrailError, ValueError):
    """A config file, cfg key or override that cannot be used; the message names the file or key."""


class UsageError(PcdetTrailError, ValueError):
    """A command-line argument or environment variable that cannot be used."""


class CheckpointError(PcdetTrailError, RuntimeError):
    """A checkpoint that is missing, corrupt, or does not fit the model; the message names the file."""


class UnknownNameError(PcdetTrailError, KeyError):
    """A cfg `NAME` that no registry knows; the message lists the known names."""

    def __str__(self) -> str:  # KeyError would print the message with quotes
        return str(self.args[0]) if self.args else ""


class DatasetError(PcdetTrailError, ValueError):
    """A data, label, calib or info file whose content cannot be used; the message names the file."""


class MissingFileError(PcdetTrailError, FileNotFoundError):
    """A file or folder the data layout or an argument needs is not there; the message names it."""


class UnsafePickleError(DatasetError):
    """A pickle that refers to a class outside the allow-list (it could run code when loaded)."""


class NonFiniteLossError(PcdetTrailError, RuntimeError):
    """The loss became NaN or inf; the message names the iteration and the loss terms."""
