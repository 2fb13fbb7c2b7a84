"""Expected mistakes: errors a user can fix, each saying what is wrong and what to do.

A :class:`UserError` is raised for a bad config, a missing or damaged file, an unknown name or
an impossible value: the input is wrong, not the code. ``edar-rl`` prints it as one line::

    edar-rl <command>: error: <what is wrong> — <what to do>

and exits with status 2 (``--debug`` or ``HYDRA_FULL_ERROR=1`` shows the traceback); every
other exception is a bug or a crash and keeps its traceback.

Each concrete class also derives from the built-in type that code and tests already catch
(``ValueError``, ``KeyError``, ``FileNotFoundError``...), so turning a ``raise ValueError(...)``
into ``raise UserValueError(...)`` changes what the CLI prints, not who catches it.

Examples:
    >>> err = UserValueError("optim.steps=-5 must be > 0", hint="pass a positive number of steps")
    >>> str(err)
    'optim.steps=-5 must be > 0 — pass a positive number of steps'
    >>> isinstance(err, ValueError)
    True
"""

from __future__ import annotations

__all__ = [
    "UserError",
    "UserValueError",
    "UserKeyError",
    "UserFileNotFoundError",
    "UserFileExistsError",
    "ConfigError",
    "format_user_error",
]


class UserError(Exception):
    """An expected mistake of the user: ``what`` went wrong, ``hint`` says what to do.

    Args:
        what: what is wrong (names the config key, file or value).
        hint: what to do about it; ``None`` when ``what`` already says it.
    """

    def __init__(self, what: str, hint: str | None = None) -> None:
        # both in args: an exception is pickled as cls(*args) (worker processes re-raise it)
        super().__init__(what, hint)
        self.what = str(what).rstrip()
        self.hint = hint

    def __str__(self) -> str:
        # KeyError's own __str__ would print the repr of the message
        what = self.what.rstrip(".")
        return f"{what} — {self.hint}" if self.hint else self.what


class UserValueError(UserError, ValueError):
    """An impossible value, a damaged file, or data that do not fit what is asked of them."""


class UserKeyError(UserError, KeyError):
    """An unknown name: a task, a preset, a view, a config key."""


class UserFileNotFoundError(UserError, FileNotFoundError):
    """A file or folder that is not there."""


class UserFileExistsError(UserError, FileExistsError):
    """An output that exists already and would be overwritten."""


class ConfigError(UserValueError):
    """A recipe config that cannot work: an unknown key, a value out of range.

    Args:
        what: what is wrong, naming the config key (``optim.steps``).
        hint: what to do.
        key: the dotted config key, when there is one.
    """

    def __init__(self, what: str, hint: str | None = None, *, key: str | None = None) -> None:
        super().__init__(what, hint)
        self.key = key


def format_user_error(command: str, err: UserError) -> str:
    """The CLI's one line for ``err``: ``edar-rl <command>: error: <what> — <what to do>``."""
    text = " ".join(str(err).split())  # one line: messages may wrap lists over several
    return f"edar-rl {command}: error: {text}"
