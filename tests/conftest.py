"""Shared pytest set-up: CPU only, XLA flags before jax, a persistent compilation cache."""

import os
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Four host devices let the sharding tests run on CPU; everything else uses device 0. The
# suite's programs run on tiny configs, so compiling them is much of its time, and XLA:CPU's
# backend at optimisation level 0 compiles faster (measured in docs/usage.md, "Tests"). The
# processes the tests start inherit both flags.
_SUITE_XLA_FLAGS = {
  "xla_force_host_platform_device_count": "--xla_force_host_platform_device_count=4",
  "xla_backend_optimization_level": "--xla_backend_optimization_level=0",
}
for _name, _flag in _SUITE_XLA_FLAGS.items():
  if _name not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _flag).strip()

import cfjax  # noqa: E402,F401  (appends the CPU fusion-emitter flag)
import jax  # noqa: E402

_CACHE = os.environ.get(
  "CFJAX_TEST_JAX_CACHE", os.path.join(tempfile.gettempdir(), "cfjax-test-jax-cache")
)
# Every program is kept (no minimum compile time), and the processes the tests start (the CLI,
# experiments, their runs) read the same cache from the environment: a smoke run's many small
# programs, compiled once by one worker, load in every later process of either worker.
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
