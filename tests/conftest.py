"""Test configuration: float64 everywhere in the tests (gradient and exactness checks)."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")
# The tests check results, not speed: XLA's CPU backend compiles without LLVM's optimizations
# and emits its fusions with the older elemental emitter instead of the MLIR fusion emitters
# (about half of the suite's time is compiling; the emitter alone took a puppet fit's compile
# from 5.2-6.2 s to 3.8 s; the operations are the same, only the last bits of rounding can differ
# where the optimizer fuses a multiply and an add). Set DIFFFFD_TEST_XLA_OPT=1 to test with the
# backend that users get. Child processes (the CLI tests) inherit the flags.
if os.environ.get("DIFFFFD_TEST_XLA_OPT", "") in ("", "0"):
    _flags = os.environ.get("XLA_FLAGS", "")
    for _flag in ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false"):
        if _flag.split("=")[0] not in _flags:
            _flags = f"{_flags} {_flag}".strip()
    os.environ["XLA_FLAGS"] = _flags
# No persistent JAX compilation cache in the tests: the user's cache stays clean and the suite
# does not pay for writing thousands of small entries (tests/test_fit_cache.py checks the cache
# in child processes with a folder of their own).
os.environ["DIFFFFD_NO_COMPILE_CACHE"] = "1"

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from hypothesis import HealthCheck, settings  # noqa: E402

settings.register_profile(
    "diffffd",
    max_examples=25,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)
settings.load_profile("diffffd")
