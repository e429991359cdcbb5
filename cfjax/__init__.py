"""cfjax: continuity-consistent chunked robot policies (ChunkFlow) in JAX and MuJoCo-MJX."""

from cfjax import _platform  # noqa: F401  (sets XLA_FLAGS before jax is imported)

_platform.use_hlo_cholesky_on_cpu()

import importlib as _importlib  # noqa: E402  (after the XLA set-up above)

__version__ = "0.1.0"

_SUBMODULES = (
  "chunking",
  "geometry",
  "losses",
  "rl_losses",
  "loss_checks",
  "history",
  "metrics",
  "filters",
  "spectra",
  "timing",
  "tables",
  "networks",
  "compiled",
  "rollouts",
  "data",
  "bc",
  "awac",
  "checkpoint",
  "train",
  "evaluation",
  "distributed",
  "config",
  "fileio",
  "checkpoint_meta",
  "video",
  "executors",
  "flags",
  "presets",
  "run_folder",
  "defaults_table",
  "plan",
  "run_env",
  "run_start",
  "env_steps",
  "interrupts",
  "critics",
  "stage_report",
)


def __getattr__(name):
  # Lazy submodules keep `import cfjax` cheap and let the CLI set flags first.
  if name in _SUBMODULES:
    return _importlib.import_module(f"cfjax.{name}")
  if name == "ChunkSpec":
    return _importlib.import_module("cfjax.chunking").ChunkSpec
  if name in ("rollout", "Trajectory", "make_rollout"):
    return getattr(_importlib.import_module("cfjax.rollouts"), name)
  if name == "evaluate":
    return _importlib.import_module("cfjax.evaluation").evaluate
  raise AttributeError(f"module 'cfjax' has no attribute {name!r}")


__all__ = ["ChunkSpec", "rollout", "evaluate", "Trajectory", "make_rollout", *_SUBMODULES]
