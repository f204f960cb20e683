"""User-facing errors.

Every failure a user can cause (bad file, bad flag, bad checkpoint) raises a subclass of
:class:`FICCError` whose message is one line naming the problem and the fix. The CLI prints it as
``error: <message>`` and exits non-zero without a traceback; library users can catch it.
"""

from __future__ import annotations


class FICCError(Exception):
    """A problem with user input; ``str(err)`` is one line that says what is wrong and how to fix it."""

    exit_code = 2

    def __init__(self, message: str) -> None:
        # Keep messages on one line so logs and terminals show them whole.
        super().__init__(" ".join(message.split()))


class CheckpointError(FICCError):
    """A checkpoint directory is missing, malformed, tampered with or incompatible."""


class DataError(FICCError):
    """A video, frame folder, array or data store cannot be used."""


class ConfigError(FICCError):
    """A configuration value or CLI flag is out of range or unknown."""


class EnvError(FICCError):
    """An environment cannot be wrapped by the requested model."""


class HubError(FICCError):
    """Pushing to or pulling from a model hub or directory registry failed."""


class WorkerError(FICCError):
    """A distributed worker kept failing; the run stopped at its last checkpoint."""

    exit_code = 1
