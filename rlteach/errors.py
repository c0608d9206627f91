"""User-facing errors.

Every mistake a user can make (an unknown env id, a bad hyperparameter, a
corrupt checkpoint, a missing ffmpeg) raises :class:`RLTeachError` with one
message that names what is wrong and what to do. The CLI prints the message
without a traceback and exits with status 2.
"""


class RLTeachError(ValueError):
    """A user error: the message says what is wrong and how to fix it."""


def require(condition: bool, message: str) -> None:
    """Raise :class:`RLTeachError` with ``message`` unless ``condition``."""
    if not condition:
        raise RLTeachError(message)
