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


class NonFiniteDataError(DatasetError):
    """A dataset episode holding NaN or infinite values; ``episode`` is its index."""

    def __init__(self, message: str, episode: int):
        super().__init__(message)
        self.episode = episode


class MissingExtraError(LssmError):
    """An optional dependency is not installed (exit code 1, like every other problem of the
    environment rather than of the input); the message names the extra that provides it."""

    def __init__(self, what: str, extra: str, detail: str = "") -> None:
        more = f" ({detail})" if detail else ""
        super().__init__(f"{what} needs the '{extra}' extra: pip install 'lssm[{extra}]'{more}")
        self.extra = extra
