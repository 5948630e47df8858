"""The persistent compilation cache: on by default in the user's cache folder, off on request,
safe with concurrent processes (diffffd/_cache.py). Each check runs in child processes with a
cache folder of their own (the test session itself runs without the cache)."""

import json
import os
import subprocess
import sys

import pytest

CHILD = r"""
import json, sys
import diffffd
imported_jax = "jax" in sys.modules
import jax, jax.numpy as jnp
from jax._src import monitoring
hits = []
monitoring.register_event_listener(
    lambda event, **kw: hits.append(event) if "cache_hits" in event else None
)
x = jax.jit(lambda a: jnp.sin(a) * 2.0 + a.sum())(jnp.arange(7.0))
print(json.dumps({"imported_jax": imported_jax, "dir": jax.config.jax_compilation_cache_dir,
                  "hits": len(hits)}))
"""


def _child(tmp_path, **env):
    e = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "DIFFFFD_"))}
    e.update(env)
    e.setdefault("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    p = subprocess.Popen(
        [sys.executable, "-c", CHILD],
        env=e,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    return p


def _result(p):
    out, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    assert "Error" not in err and "rror reading" not in err, err  # no cache read warnings
    return json.loads(out.strip().splitlines()[-1])


def _entries(folder):
    return sorted(f for f in os.listdir(folder) if f.endswith("-cache")) if folder.exists() else []


def test_the_cache_is_on_by_default_in_the_user_cache_folder(tmp_path):
    folder = tmp_path / "xdg" / "diffffd" / "jax"
    first = _result(_child(tmp_path))
    assert first["imported_jax"] is False  # configuring the cache does not import JAX
    assert first["dir"] == str(folder) and first["hits"] == 0
    entries = _entries(folder)
    assert entries
    second = _result(_child(tmp_path))
    assert second["hits"] >= 1 and _entries(folder) == entries  # loaded, not compiled again


def test_the_cache_can_be_turned_off_or_moved(tmp_path):
    off = _result(_child(tmp_path, DIFFFFD_NO_COMPILE_CACHE="1"))
    assert off["dir"] is None and not (tmp_path / "xdg").exists()
    moved = _result(_child(tmp_path, DIFFFFD_CACHE_DIR=str(tmp_path / "mine")))
    assert moved["dir"] == str(tmp_path / "mine" / "jax") and _entries(tmp_path / "mine" / "jax")
    own = _result(_child(tmp_path, JAX_COMPILATION_CACHE_DIR=str(tmp_path / "jaxown")))
    assert own["dir"] == str(tmp_path / "jaxown")  # the user's own JAX setting wins


@pytest.mark.parametrize("n", [3])
def test_concurrent_processes_share_one_cache(tmp_path, n):
    # JAX writes entries with a plain write_bytes; diffffd sets a size limit, which makes JAX
    # take a file lock (filelock) around every read and write: no half-written entry is read.
    procs = [_child(tmp_path) for _ in range(n)]
    results = [_result(p) for p in procs]
    assert all(r["dir"] == results[0]["dir"] for r in results)
    assert (tmp_path / "xdg" / "diffffd" / "jax" / ".lockfile").exists()
    assert _result(_child(tmp_path))["hits"] >= 1
