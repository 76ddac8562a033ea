"""Typed errors raised by the library; the CLI turns them into one-line messages.

``UsageError`` means the user asked for something invalid (exit code 2); every other
``LssmError`` is a failure while doing valid work (exit code 1).
"""


class LssmError(Exception):
    """Base class of every error lssm raises on purpose."""

    exit_code = 1


class UsageError(LssmError):
    """Invalid arguments, names or values given by the user."""

    exit_code = 2


class ConfigError(UsageError):
    """A config file that cannot be read or fails validation."""


class DatasetError(LssmError):
    """A file that is not a readable lssm dataset, or a write that cannot proceed."""


class OutputExistsError(UsageError):
    """``--out`` names an existing file and neither append, resume nor overwrite was asked for."""


DatasetExistsError = OutputExistsError  # the name datasets raised it under first


class OutputLockedError(LssmError):
    """Another process is writing the output (it holds its lock)."""
