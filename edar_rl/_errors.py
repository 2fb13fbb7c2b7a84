"""The one way edar_rl reports a missing key: what is missing, what is there, what to do.

Every module that reads an entry from a TensorDict, a spec, a checkpoint's metadata or a file
raises :func:`missing_key_error` when it is absent, so every such message has the same shape::

    <what is missing>. Keys present: [<the keys, sorted>]. <what to do>
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from tensordict import TensorDictBase
    from torchrl.data import Composite

__all__ = ["keys_present", "missing_key_error"]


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
) -> KeyError:
    """The ``KeyError`` for an absent entry: ``"<message>. <noun> present: [...]. <hint>"``.

    Returned, not raised, so that the caller writes ``raise missing_key_error(...)`` and the
    traceback ends where the key was looked up.

    Args:
        message: what is missing, and who needs it (a trailing period is dropped).
        present: what is there instead (see :func:`keys_present`).
        hint: what to do about it, appended as a last sentence.
        noun: what the listed names are (``"Keys"``, ``"Observations"``, ``"Arrays"``...).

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
    if hint:
        text += f" {hint}"
    return KeyError(text)
