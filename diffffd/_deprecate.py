"""Deprecation shims: old names and old keyword arguments keep working, with a warning that
names the new call.

:func:`settings_keywords` lets a function that now takes a settings object (``render=``,
``playback=``, ``cleanup=``...) still accept the settings' fields as keywords, the way it did
before: the fields are folded into the object (on top of one given, or of the default) and a
:class:`DeprecationWarning` says what to write instead. :func:`renamed` does the same for a
name that moved.

Examples:
    >>> import dataclasses, warnings
    >>> @dataclasses.dataclass(frozen=True)
    ... class Opts:
    ...     size: int = 1
    >>> @settings_keywords("opts", Opts)
    ... def f(x, *, opts=None):
    ...     return x * (opts or Opts()).size
    >>> with warnings.catch_warnings(record=True) as seen:
    ...     warnings.simplefilter("always")
    ...     f(2, size=3)
    6
    >>> print(seen[0].message)
    f(size=...) is deprecated; pass opts=Opts(size=...) instead.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from collections.abc import Callable
from typing import Any

__all__ = ["settings_keywords", "renamed", "warn_deprecated"]


def warn_deprecated(message: str, *, stacklevel: int = 3) -> None:
    """Emit a :class:`DeprecationWarning` (``message`` names the new call)."""
    warnings.warn(message, DeprecationWarning, stacklevel=stacklevel)


def settings_keywords(param: str, cls: type, *, default: Callable[[], Any] | None = None):
    """Decorator: the fields of the dataclass ``cls`` given as keywords go into ``param``.

    ``f(..., field=value)`` becomes ``f(..., param=dataclasses.replace(base, field=value))``
    where ``base`` is the ``param`` given, else ``default()`` (else ``cls()``), with a
    :class:`DeprecationWarning`. A keyword that is neither a parameter of the function nor a
    field of ``cls`` raises the usual ``TypeError``.
    """
    fields = {f.name for f in dataclasses.fields(cls)}

    def decorate(fn):
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            moved = {k: kwargs.pop(k) for k in list(kwargs) if k in fields}
            if moved:
                names = ", ".join(f"{k}=..." for k in moved)
                warn_deprecated(
                    f"{fn.__name__}({names}) is deprecated; pass "
                    f"{param}={cls.__name__}({names}) instead."
                )
                base = kwargs.get(param)
                if base is None:
                    base = default() if default is not None else cls()
                kwargs[param] = dataclasses.replace(base, **moved)
            return fn(*args, **kwargs)

        wrapper.__deprecated_keywords__ = tuple(sorted(fields))
        return wrapper

    return decorate


def renamed(old: str, new: Callable, *, where: str = "diffffd") -> Callable:
    """A callable ``old`` that warns and calls ``new`` (an old public name kept working)."""

    @functools.wraps(new)
    def wrapper(*args, **kwargs):
        warn_deprecated(f"{where}.{old} is deprecated; use {where}.{new.__name__} instead.")
        return new(*args, **kwargs)

    wrapper.__name__ = old
    return wrapper


class _AliasMeta(type):
    """Metaclass of :func:`record_alias` classes: calling warns and builds the new record;
    ``isinstance(x, Old)`` is ``isinstance(x, New)``."""

    def __call__(cls, *args, **kwargs):
        warn_deprecated(cls._message)
        return cls._make(*args, **kwargs)

    def __instancecheck__(cls, obj) -> bool:
        return isinstance(obj, cls._target)

    def __subclasscheck__(cls, sub) -> bool:
        return issubclass(sub, cls._target)


def record_alias(name: str, target: type, make: Callable, message: str, doc: str) -> type:
    """An old record class ``name`` that now stands for ``target``: ``name(...)`` warns with
    ``message`` and returns ``make(...)`` (a ``target``); isinstance checks see ``target``."""
    return _AliasMeta(
        name,
        (),
        {
            "_target": target,
            "_make": staticmethod(make),
            "_message": message,
            "__doc__": doc,
            "__module__": target.__module__,
        },
    )
