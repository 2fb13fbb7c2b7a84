"""Expected mistakes: errors a user can fix, each saying what is wrong and what to do.

A :class:`UserError` is raised for a bad config, a missing or damaged file, an unknown name or
an impossible value: the input is wrong, not the code. ``edar-rl`` prints it as one line::

    edar-rl <command>: error: <what is wrong> — <what to do>

and exits with status 2 (``--debug`` or ``HYDRA_FULL_ERROR=1`` shows the traceback); every
other exception is a bug or a crash and keeps its traceback.

Each concrete class also derives from the built-in type that code and tests already catch
(``ValueError``, ``KeyError``, ``FileNotFoundError``...), so turning a ``raise ValueError(...)``
into ``raise UserValueError(...)`` changes what the CLI prints, not who catches it.

A missing key is reported one way everywhere: every module that reads an entry from a
TensorDict, a spec, a checkpoint's metadata or a file raises :func:`missing_key_error` when it
is absent, so every such message has the same shape::

    <what is missing>. Keys present: [<the keys, sorted>]. <what to do>

Examples:
    >>> err = UserValueError("optim.steps=-5 must be > 0", hint="pass a positive number of steps")
    >>> str(err)
    'optim.steps=-5 must be > 0 — pass a positive number of steps'
    >>> isinstance(err, ValueError)
    True
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from tensordict import TensorDictBase
    from torchrl.data import Composite

__all__ = [
    "UserError",
    "UserValueError",
    "UserKeyError",
    "UserFileNotFoundError",
    "UserFileExistsError",
    "ConfigError",
    "damaged_file",
    "format_user_error",
    "keys_present",
    "missing_key_error",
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


@contextlib.contextmanager
def damaged_file(path: str | Path, *, what: str = "file", hint: str) -> Iterator[None]:
    """Report any failure to read ``path`` inside the block as a damaged file, in one line.

    Wraps the library call that parses one file of an external dataset (a JSON, parquet, video,
    image, HDF5 or ``.npz`` file): whatever that library raises on a truncated or garbled file
    (``JSONDecodeError``, ``ArrowInvalid``, ``InvalidDataError``, ``OSError``, ``BadZipFile``...)
    becomes a :class:`UserValueError` naming the file and the library's first line. Keep the block
    to the read itself, so that a bug of ours is never reported as a damaged file. A
    :class:`UserError` raised inside passes unchanged.

    Args:
        path: the file being read.
        what: what the file is (``"LeRobot metadata file"``), for the message.
        hint: what to do (re-download, re-convert...).

    Examples:
        >>> import json
        >>> try:
        ...     with damaged_file("meta/info.json", what="LeRobot metadata file", hint="re-download it"):
        ...         json.loads("{not json")
        ... except UserValueError as err:
        ...     print(err)
        LeRobot metadata file meta/info.json is damaged (JSONDecodeError: Expecting property name enclosed in double quotes: line 1 column 2 (char 1)) — re-download it
    """
    try:
        yield
    except (UserError, ImportError, MemoryError):
        raise
    except Exception as err:  # noqa: BLE001 - every parser's own error type, from a block that only reads
        first = (str(err).strip().splitlines() or [""])[0]
        reason = f"{type(err).__name__}: {first}" if first else type(err).__name__
        raise UserValueError(f"{what} {path} is damaged ({reason})", hint=hint) from err


def format_user_error(command: str, err: UserError) -> str:
    """The CLI's one line for ``err``: ``edar-rl <command>: error: <what> — <what to do>``."""
    text = " ".join(str(err).split())  # one line: messages may wrap lists over several
    return f"edar-rl {command}: error: {text}"


def keys_present(source: TensorDictBase | Composite | Mapping | Iterable) -> list:
    """The keys of ``source``, sorted by their string form.

    Args:
        source: a TensorDict or a :class:`~torchrl.data.Composite` spec (its nested leaf keys,
            nested keys as tuples), a mapping (its keys) or an iterable of names.

    Returns:
        The sorted list.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> keys_present(TensorDict({("observation", "state"): torch.zeros(1), "action": torch.zeros(1)}, []))
        [('observation', 'state'), 'action']
    """
    # duck-typed, so that light modules (normalisation, dataset readers) need not import torchrl
    keys_of = getattr(source, "keys", None)
    if keys_of is None:
        keys = source
    else:
        try:
            keys = keys_of(True, True)  # a TensorDict or a Composite: nested leaf keys
        except TypeError:
            keys = keys_of()  # a plain mapping
    return sorted(keys, key=str)


def missing_key_error(
    message: str,
    present: TensorDictBase | Composite | Mapping | Iterable,
    *,
    hint: str | None = None,
    noun: str = "Keys",
    user: bool = False,
) -> KeyError:
    """The ``KeyError`` for an absent entry: ``"<message>. <noun> present: [...]. <hint>"``.

    Returned, not raised, so that the caller writes ``raise missing_key_error(...)`` and the
    traceback ends where the key was looked up.

    Args:
        message: what is missing, and who needs it (a trailing period is dropped).
        present: what is there instead (see :func:`keys_present`).
        hint: what to do about it, appended as a last sentence.
        noun: what the listed names are (``"Keys"``, ``"Observations"``, ``"Arrays"``...).
        user: the input is wrong, not the code (a file of a dataset misses an array): a
            :class:`UserKeyError`, which the CLI prints as one line ending in ``— <hint>``.

    Returns:
        The error.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> missing_key_error("EDARModule needs 'action'", TensorDict({"x": torch.zeros(1)}, []),
        ...                   hint="Pass action_key=.")
        KeyError("EDARModule needs 'action'. Keys present: ['x']. Pass action_key=.")
    """
    text = f"{message.rstrip('.')}. {noun} present: {keys_present(present)}."
    if user:
        return UserKeyError(text, hint=hint)
    if hint:
        text += f" {hint}"
    return KeyError(text)
