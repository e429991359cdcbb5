"""cfjax.executors and chunking's kinds: one registration adds an executor everywhere."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from cfjax import chunking
from cfjax import config as config_lib
from cfjax import executors
from cfjax import train
from cfjax.chunking import ChunkSpec


@pytest.fixture
def scratch_registries():
  """Registrations made in a test vanish after it (the registries are restored in place: one
  dict each, whichever module names it)."""
  saved = [(registry, dict(registry)) for registry in (chunking.KINDS, executors.REGISTRY)]
  yield
  for registry, entries in saved:
    registry.clear()
    registry.update(entries)


def test_the_builtin_lists_derive_from_the_registry():
  assert executors.names() == (
    "chunkflow",
    "none",
    "latest",
    "temporal_ensemble",
    "temporal_ensemble_stride",
    "ema",
    "blend_ema",
    "savgol",
    "butterworth",
    "spline",
    "rtc",
    "rtc_train",
    "bid",
    "bid_contrast",
  )
  default = executors.names(default=True)
  assert config_lib.TrainConfig().eval_executor_names == default
  assert default == names_where(lambda e: e.default)
  core = executors.names(core=True)
  assert core == ("chunkflow", "none", "latest", "temporal_ensemble")
  assert set(core) <= set(default)
  chain = config_lib.resolve("cpu", env="arm_chain")
  assert chain.eval_executor_names == core
  assert "temporal_ensemble_stride" not in executors.names(main_table=True)
  # RTC guides a flow policy's denoising; BID samples either head.
  assert executors.REGISTRY["rtc"].heads == ("flow",)
  assert executors.REGISTRY["bid"].heads == ("gaussian", "flow")


def names_where(predicate):
  return tuple(name for name, entry in executors.REGISTRY.items() if predicate(entry))


def test_a_registered_executor_reaches_flags_checks_and_the_builder(scratch_registries):
  c = config_lib.resolve("smoke", te_m=0.5)
  with pytest.raises(ValueError, match="dummy"):
    config_lib.resolve("smoke", eval_executors="chunkflow,dummy")
  executors.register(
    executors.RunExecutor(
      "dummy", "temporal_ensemble", lambda c: {"m": 2 * c.te_m}, default=True, main_table=False
    )
  )
  assert "dummy" in executors.names(default=True)
  assert "dummy" not in executors.names(main_table=True)
  run = config_lib.resolve("smoke", te_m=0.5, eval_executors="chunkflow,dummy")
  built = executors.build(run)
  assert list(built) == ["chunkflow", "dummy"]
  assert built["dummy"].name == "temporal_ensemble" and built["dummy"].m == 1.0
  cli, _ = train.parse_args(["--preset=smoke", "--eval-executors=chunkflow,dummy"])
  assert cli.eval_executor_names == ("chunkflow", "dummy")
  with pytest.raises(ValueError, match="already registered"):
    executors.register(executors.RunExecutor("dummy", "latest"))
  with pytest.raises(ValueError, match=r"unknown executor name\(s\) \['nope'\]"):
    executors.build(c, ["nope"])


@pytest.mark.parametrize(
  "kwargs,match",
  [
    (dict(name="x", kind="nope"), "unknown kind 'nope'"),
    (dict(name="a,b", kind="latest"), "without commas"),
    (dict(name="x", kind="latest", geometry="wide"), "geometry must be one of"),
    (dict(name="x", kind="latest", core=True), "must also run by default"),
  ],
)
def test_bad_registrations_are_refused(kwargs, match):
  with pytest.raises(ValueError, match=match):
    executors.RunExecutor(**kwargs)


def test_a_registered_kind_is_built_and_executed_by_the_shared_mechanism(scratch_registries):
  # A plan kind that blends with the cosine ramp by default: the same executor as 'blend' with
  # schedule='cosine', through make_executor and execute_chunks with no other change.
  chunking.register_kind(
    chunking.ExecutorKind(
      "cosine_blend",
      weighting="blend",
      options=(("schedule", "cosine"), ("blend_against", "plan")),
    )
  )
  spec = ChunkSpec(6, 4, 1)
  new = chunking.make_executor("cosine_blend", spec)
  ref = chunking.make_executor("blend", spec, schedule="cosine", blend_against="plan")
  assert new.weights == ref.weights and new.query_period == ref.query_period == 2
  chunks = jax.random.normal(jax.random.PRNGKey(0), (8, 6, 2))
  run = jax.jit(chunking.execute_chunks, static_argnums=(0, 2))
  np.testing.assert_allclose(run(new, chunks, 15), run(ref, chunks, 15), rtol=0, atol=0)
  with pytest.raises(ValueError, match="already registered"):
    chunking.register_kind(chunking.ExecutorKind("cosine_blend"))
  with pytest.raises(ValueError, match="unknown options"):
    chunking.ExecutorKind("x", options=(("gain", 1.0),))
  with pytest.raises(ValueError, match="needs a 'schedule'"):
    chunking.ExecutorKind("x", weighting="blend")
  # A run-level name for the new kind is one more registration.
  executors.register(executors.RunExecutor("cosine", "cosine_blend"))
  built = executors.build(config_lib.resolve("smoke", eval_executors="chunkflow,cosine"))
  assert built["cosine"].schedule == "cosine"
