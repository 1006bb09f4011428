"""Small value checks shared by the configuration classes."""

from __future__ import annotations


def is_count(value, minimum: int = 1) -> bool:
    """Whether ``value`` is an integer (not a bool) of at least ``minimum``."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= minimum


_NAME_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-.")


def check_name(name, what: str) -> str:
    """``name`` when it can become one file or folder name inside a folder of ours (letters,
    digits, ``_``, ``-``, ``.``; not ``.`` or ``..``, not hidden); else ValueError naming
    ``what``: a name read from a manifest, a table or the command line never reaches outside
    the folder it is joined to."""
    ok = (
        isinstance(name, str)
        and 0 < len(name) <= 200
        and set(name) <= _NAME_CHARS
        and not name.startswith(".")
    )
    if not ok:
        raise ValueError(
            f"{what} {name!r} is not a plain file name (letters, digits, '_', '-', '.'; not "
            "hidden, no path separators): it would be used as a path"
        )
    return name
