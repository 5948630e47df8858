"""A persistent JAX compilation cache, on by default (the user's cache folder).

A fresh process that fits, renders or animates compiles the same XLA programs as the last one;
JAX's persistent cache stores them on disk, so the second process loads them instead of
compiling. :func:`configure` runs when ``diffffd`` is imported and costs nothing (it does not
import JAX): it points JAX at

    ``$DIFFFFD_CACHE_DIR/jax``, else ``$XDG_CACHE_HOME/diffffd/jax``, else
    ``~/.cache/diffffd/jax``

with every program cached (minimum compile time and entry size 0) and a size limit of 2 GiB
(least recently used entries are evicted). The limit also turns on JAX's file lock around
every cache read and write (``filelock``): JAX writes an entry with a plain
``Path.write_bytes`` (not atomic), and the lock keeps a concurrent process from reading a
half-written entry. Set ``DIFFFFD_NO_COMPILE_CACHE=1`` to turn it off (or ``diffffd fit
--no-compile-cache``). A cache folder the user already chose for JAX
(``JAX_COMPILATION_CACHE_DIR`` or ``jax.config``) is left alone.

If JAX is already imported, the settings go to ``jax.config``; otherwise to the ``JAX_*``
environment variables that JAX reads when it is imported (inherited by child processes, which
is what a pool of fitting processes wants).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

__all__ = ["cache_dir", "configure", "disabled"]

_MAX_SIZE = 2 * 1024**3
_MARK = "DIFFFFD_SET_JAX_CACHE"  # the folder diffffd put into JAX_COMPILATION_CACHE_DIR


def disabled() -> bool:
    """True when ``DIFFFFD_NO_COMPILE_CACHE`` is set to anything but ``""`` or ``"0"``."""
    return os.environ.get("DIFFFFD_NO_COMPILE_CACHE", "").strip() not in ("", "0")


def cache_dir() -> Path:
    """The folder of diffffd's JAX compilation cache (whether or not it is enabled)."""
    root = os.environ.get("DIFFFFD_CACHE_DIR")
    if root:
        return Path(root).expanduser() / "jax"
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "diffffd" / "jax"


def _settings(folder: Path) -> dict:
    return {
        "jax_compilation_cache_dir": str(folder),
        "jax_persistent_cache_min_compile_time_secs": 0.0,
        "jax_persistent_cache_min_entry_size_bytes": 0,
        "jax_compilation_cache_max_size": _MAX_SIZE,
    }


def configure() -> Path | None:
    """Turn the persistent compilation cache on (idempotent); returns its folder or None."""
    env = os.environ
    if disabled():
        # Undo what a parent diffffd process put into our environment.
        if env.get(_MARK) and env.get("JAX_COMPILATION_CACHE_DIR") == env.get(_MARK):
            for key in _settings(Path()):
                env.pop(key.upper(), None)
            env.pop(_MARK, None)
            if "jax" in sys.modules:
                sys.modules["jax"].config.update("jax_compilation_cache_dir", None)
        return None
    folder = cache_dir()
    jax = sys.modules.get("jax")
    if jax is not None and hasattr(jax, "config"):
        current = jax.config.jax_compilation_cache_dir
        if current is not None and current != str(folder):
            return Path(current)  # the user's own choice
        for key, value in _settings(folder).items():
            jax.config.update(key, value)
        return folder
    current = env.get("JAX_COMPILATION_CACHE_DIR")
    if current and current != env.get(_MARK):
        return Path(current)
    for key, value in _settings(folder).items():
        env[key.upper()] = str(value)
    env[_MARK] = str(folder)
    return folder
