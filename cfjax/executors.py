"""The run's executors by short name: one registry that the CLI, the evaluation and the paper
tables read.

A :class:`RunExecutor` names an executor of a run (``chunkflow``, ``temporal_ensemble``,
``savgol``, ...): the :mod:`cfjax.chunking` kind it builds, its options as a function of the
run's config, the geometry it runs at and whether it is evaluated by default. Adding an
executor is its kind (``chunking.register_kind``, when it is a new mechanism) plus one
:func:`register` here; ``--eval-executors``' choices and default, the checks of a stored
config, the long-horizon presets' short list and ``experiments.paper``'s main table all derive
from :data:`REGISTRY`.

Usage::

  from cfjax import executors
  executors.build(config, ["chunkflow", "none"])  # {name: chunking.Executor}
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Sequence

from cfjax import chunking
from cfjax import executor_kinds
from cfjax import run_env

# A run's cfjax.config.TrainConfig (this module sits below cfjax.config, which reads it).
TrainConfig = Any

GEOMETRIES = ("run", "no_overlap")


def _no_options(c: TrainConfig) -> dict[str, Any]:
  del c
  return {}


@dataclasses.dataclass(frozen=True)
class RunExecutor:
  """One named executor of a run.

  Attributes:
    name: the short name (``--eval-executors``, tables, results.json).
    kind: the :mod:`cfjax.chunking` kind it builds (``chunking.kind_names()``).
    options: ``options(config) -> {option: value}`` of ``chunking.make_executor``, read from
      the run's :class:`~cfjax.config.TrainConfig` (e.g. ``te_m``, ``blend_against``).
    geometry: ``"run"`` (the run's L, O and the evaluated delay) or ``"no_overlap"`` (the
      run's L with O = 0 and d = 0: raw chunks back to back).
    default: evaluated by default (``--eval-executors``' default).
    core: in the short list that long-horizon env presets evaluate (implies ``default``).
    main_table: a row of ``experiments.paper``'s main table.
    doc: one line for help texts and docs.
    heads: the policy heads (``--policy-head``) it runs with.
  """

  name: str
  kind: str
  options: Callable[[Any], dict[str, Any]] = _no_options
  geometry: str = "run"
  default: bool = False
  core: bool = False
  main_table: bool = True
  doc: str = ""
  heads: tuple[str, ...] = ("gaussian", "flow")

  def __post_init__(self):
    if not self.name or "," in self.name or self.name != self.name.strip():
      raise ValueError(f"executor name must be a non-empty word without commas, got {self.name!r}")
    if self.kind not in chunking.KINDS:
      raise ValueError(
        f"executor {self.name!r}: unknown kind {self.kind!r}; kinds: {chunking.kind_names()}"
      )
    if self.geometry not in GEOMETRIES:
      raise ValueError(
        f"executor {self.name!r}: geometry must be one of {GEOMETRIES}, got {self.geometry!r}"
      )
    if self.core and not self.default:
      raise ValueError(f"executor {self.name!r}: a core executor must also run by default")

  def build(self, c: TrainConfig, spec: chunking.ChunkSpec) -> chunking.Executor:
    """The executor on the run's policy; ``spec`` is the run's geometry at the evaluated
    delay."""
    if self.geometry == "no_overlap":
      spec = chunking.ChunkSpec(spec.L, 0, 0)
    return chunking.make_executor(self.kind, spec, **self.options(c))


REGISTRY: dict[str, RunExecutor] = {}


def register(entry: RunExecutor) -> RunExecutor:
  """Adds ``entry`` to :data:`REGISTRY` (refusing a name already taken); returns it."""
  return executor_kinds.add_to_registry(REGISTRY, entry, RunExecutor, "register", "executor")


def names(
  *, default: bool | None = None, core: bool | None = None, main_table: bool | None = None
) -> tuple[str, ...]:
  """The registered names in registration order, optionally only those whose ``default`` /
  ``core`` / ``main_table`` attribute equals the given value."""
  wanted = {"default": default, "core": core, "main_table": main_table}
  return tuple(
    name
    for name, entry in REGISTRY.items()
    if all(value is None or getattr(entry, key) == value for key, value in wanted.items())
  )


def check_names(selected: Sequence[str], what: str = "--eval-executors") -> tuple[str, ...]:
  """``selected`` as a tuple, refusing unknown names (naming them and the registered ones)."""
  selected = tuple(selected)
  unknown = [n for n in selected if n not in REGISTRY]
  if unknown:
    raise ValueError(f"{what}: unknown executor name(s) {unknown}; choose from {names()}")
  return selected


def build(
  c: TrainConfig, selected: Sequence[str] | None = None, delay: int | None = None
) -> dict[str, chunking.Executor]:
  """ChunkFlow's executor and the baselines on the run's policy (same L), by short name.

  Args:
    c: the run's config.
    selected: names from :data:`REGISTRY` (default the run's ``--eval-executors``).
    delay: the executors' inference delay d (default ``--eval-delay``, else the run's
      ``--delay``; ``no_overlap`` executors keep d = 0, as O = 0 requires).

  Returns:
    ``{name: chunking.Executor}`` in the order asked for.
  """
  selected = c.eval_executor_names if selected is None else check_names(selected, "executors")
  delay = evaluated_delay(c) if delay is None else delay
  try:
    spec = chunking.ChunkSpec(c.chunk_len, c.overlap, delay)
  except ValueError as e:
    raise ValueError(f"--eval-delay={delay}: {e}") from None
  return {name: REGISTRY[name].build(c, spec) for name in selected}


def evaluated_delay(c: TrainConfig) -> int:
  """The inference delay the evaluation runs at: ``--eval-delay``, else the run's ``--delay``."""
  return c.eval_delay if c.eval_delay >= 0 else c.delay


def control_hz(c: TrainConfig) -> float:
  """The run's env's control rate (its config with ``--env-options``; no model is built)."""
  import envs  # pylint: disable=import-outside-toplevel

  return float(envs.config_with(c.env, **run_env.options(c)).control_hz)


# ----------------------------------------------------------------------------------------------
# The built-in executors.


def _causal_filter(design: str) -> Callable[[Any], dict[str, Any]]:
  def options(c: TrainConfig) -> dict[str, Any]:
    from cfjax import filters  # pylint: disable=import-outside-toplevel

    return {"post_filter": filters.causal_filter(design, control_hz=control_hz(c))}

  return options


for _entry in (
  RunExecutor(
    "chunkflow",
    "blend",
    lambda c: {"blend_against": c.blend_against},
    default=True,
    core=True,
    doc="ChunkFlow's overlap blend on the run's geometry (--blend-against)",
  ),
  RunExecutor(
    "none",
    "none",
    geometry="no_overlap",
    default=True,
    core=True,
    doc="raw chunks back to back (O = 0, one query every L steps)",
  ),
  RunExecutor(
    "latest", "latest", default=True, core=True, doc="the newest chunk overrides the plan"
  ),
  RunExecutor(
    "temporal_ensemble",
    "temporal_ensemble",
    lambda c: {"m": c.te_m},
    default=True,
    core=True,
    doc="ACT's temporal ensembling, a new chunk every control step (--te-m)",
  ),
  RunExecutor(
    "temporal_ensemble_stride",
    "temporal_ensemble",
    lambda c: {"m": c.te_m, "query_every": "stride"},
    default=True,
    main_table=False,
    doc="temporal ensembling at chunkflow's query rate (a new chunk every S steps)",
  ),
  RunExecutor(
    "ema",
    "ema",
    lambda c: {"alpha": c.ema_alpha},
    default=True,
    doc="EMA (--ema-alpha) over latest",
  ),
  RunExecutor(
    "blend_ema",
    "blend_ema",
    lambda c: {"alpha": c.ema_alpha, "blend_against": c.blend_against},
    doc="EMA over chunkflow's blend (paper Table A2)",
  ),
  *(
    RunExecutor(
      design,
      "latest",
      _causal_filter(design),
      doc=f"latest through a causal {design} filter, online at the env's control rate",
    )
    for design in ("savgol", "butterworth", "spline")
  ),
  RunExecutor(
    "rtc",
    "rtc",
    lambda c: {"max_guidance": c.rtc_max_guidance, "guidance_schedule": c.rtc_schedule},
    main_table=False,
    heads=("flow",),
    doc="real-time chunking: each chunk inpainted toward the plan (--rtc-max-guidance)",
  ),
  RunExecutor(
    "rtc_train",
    "rtc_train",
    main_table=False,
    heads=("flow",),
    doc="training-time RTC: each chunk drawn with the plan's d frozen steps given clean "
    "(train with --rtc-train-delay)",
  ),
  RunExecutor(
    "bid",
    "bid",
    lambda c: {"num_samples": c.bid_samples, "guidance_schedule": c.rtc_schedule},
    main_table=False,
    doc="bidirectional decoding, backward coherence: the closest to the plan of --bid-samples",
  ),
  RunExecutor(
    "bid_contrast",
    "bid",
    lambda c: {
      "num_samples": c.bid_samples,
      "num_references": max(1, c.bid_samples // 2),
      "guidance_schedule": c.rtc_schedule,
    },
    main_table=False,
    doc="bidirectional decoding with forward contrast against the run's BC checkpoint "
    "(references: half of --bid-samples); needs AWAC",
  ),
):
  register(_entry)
