"""Safe file names: a name an operator typed, turned into a path that stays inside its folder.

The console saves and loads files by a name the operator gives over HTTP or in
viser (theta files, presets, recordings). A name is only ever a *plain name*:
letters, digits, ``.``, ``_`` and ``-``, starting with a letter or digit, at most
:data:`MAX_NAME_LENGTH` characters, without ``..`` anywhere. That rules out, before
the file system is touched, every way out of the folder: ``../x``, ``a/../../b``,
``/etc/passwd``, ``C:\\x``, a URL-encoded ``..%2f``, a NUL byte, a leading dot (hidden
files) and overlong names. :func:`safe_path` then resolves the path and refuses it
unless it still lies inside the folder, so a symbolic link planted in the folder
that points elsewhere is refused too.

Every refusal is an :class:`UnsafeNameError`, a ValueError whose message says what
kind of name is wanted (the REST API answers it with 422 and that message).
"""

from __future__ import annotations

import re
from pathlib import Path

__all__ = ["MAX_NAME_LENGTH", "NAME_RULE", "UnsafeNameError", "safe_stem", "safe_path"]

MAX_NAME_LENGTH = 80
"""The longest name accepted (without its suffix)."""

_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")



def _rule(max_length: int) -> str:
    """What a valid name looks like, in words (part of every refusal)."""
    return (f"use letters, digits, '.', '_' and '-' only, starting with a letter or digit, at most "
            f"{max_length} characters (no path, no '..')")


NAME_RULE = _rule(MAX_NAME_LENGTH)
"""What a valid name looks like (with the default length), in words."""


class UnsafeNameError(ValueError):
    """A file name that is not a plain name, or whose file would lie outside its folder."""


def _shown(name: object) -> str:
    """``name`` for a message: repr, cut short (an overlong name is not echoed in full)."""
    text = repr(name)
    return text if len(text) <= 60 else text[:57] + "...'"


def safe_stem(name: object, *, suffix: str = "", what: str = "file", max_length: int = MAX_NAME_LENGTH) -> str:
    """``name`` without ``suffix`` (if it ends with it), checked to be a plain name.

    Args:
        name: what the operator gave (any object: only a ``str`` can pass).
        suffix: the file type's suffix, e.g. ``".json"``; a name that ends with it
            is taken without it (``theta_m0.json`` -> ``theta_m0``).
        what: what the file is, for the message ("theta file", "preset").
        max_length: the longest name accepted, without the suffix.

    Raises:
        UnsafeNameError: not a string, empty, too long, a path, ``..``, a leading
            dot, a NUL or any other character outside letters, digits, ``._-``.
    """
    if not isinstance(name, str):
        raise UnsafeNameError(f"{what} name must be a string, got {type(name).__name__}")
    text = name.strip()
    if suffix and text.endswith(suffix) and len(text) > len(suffix):
        text = text[: -len(suffix)]
    if not text:
        raise UnsafeNameError(f"{what} name is empty; {_rule(max_length)}")
    if len(text) > max_length:
        raise UnsafeNameError(f"{what} name {_shown(name)} has {len(text)} characters; {_rule(max_length)}")
    if _NAME.fullmatch(text) is None or ".." in text:
        raise UnsafeNameError(f"{what} name {_shown(name)}: {_rule(max_length)}")
    return text


def safe_path(
    folder: Path | str, name: object, *, suffix: str = "", what: str = "file", max_length: int = MAX_NAME_LENGTH
) -> Path:
    """The path of file ``name`` (plus ``suffix``) in ``folder``, checked to stay inside it.

    The name must pass :func:`safe_stem`; the path is then resolved (following any
    symbolic link) and must still lie inside the resolved folder. The folder need
    not exist yet (a save creates it).

    Returns:
        ``folder / (stem + suffix)`` (not resolved: what the caller would have built).

    Raises:
        UnsafeNameError: see :func:`safe_stem`, or the file is a link that leads out of ``folder``.
    """
    stem = safe_stem(name, suffix=suffix, what=what, max_length=max_length)
    folder = Path(folder)
    path = folder / f"{stem}{suffix}"
    root = folder.resolve()
    target = path.resolve()
    if target != root and root not in target.parents:
        raise UnsafeNameError(f"{what} {stem!r} is a link to a file outside {folder}; refused")
    return path
