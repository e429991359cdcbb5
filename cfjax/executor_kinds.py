"""Executor kinds (docs/design.md §1): the registry :func:`cfjax.chunking.make_executor` builds
from (:class:`ExecutorKind`, :func:`register_kind`), the options a kind may take with their
checks (:data:`OPTION_CHECKS`), their defaults, and the causal post-filter
(:class:`LinearFilter`). Re-exported by :mod:`cfjax.chunking`; add a kind here.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from cfjax import flow
from cfjax.geometry import check_schedule

BLEND_AGAINST = ("raw", "plan")


@dataclasses.dataclass(frozen=True)
class LinearFilter:
  """A causal linear filter of the executed actions, run online inside the executor:
  ``y_t = Σ_i b[i] x_{t-i} - Σ_j a[j] y_{t-1-j}`` (``a`` without the leading 1), started in
  steady state at ``y_0 = x_0`` (the histories filled with ``x_0``). Designs:
  :func:`cfjax.filters.causal_filter`.

  Attributes:
    name: what it is (``"savgol"``, ``"butterworth"``, ``"spline"``, ...), for tables.
    b: feed-forward coefficients, newest input first (at least one).
    a: feedback coefficients ``a_1, a_2, ...`` (empty for an FIR filter).
  """

  name: str
  b: tuple[float, ...]
  a: tuple[float, ...] = ()

  def __post_init__(self):
    if not self.b or not all(math.isfinite(v) for v in (*self.b, *self.a)):
      raise ValueError(f"filter {self.name!r} needs finite coefficients, at least one b")

  @property
  def order(self) -> int:
    """K, the past inputs and outputs the filter keeps."""
    return max(len(self.b) - 1, len(self.a), 1)


ENSEMBLE_QUERIES = ("step", "stride")

# Paper Table A2's best combination uses EMA alpha = 0.3; ACT's temporal-ensemble default m.
DEFAULT_EMA_ALPHA = 0.3
DEFAULT_ENSEMBLE_M = 0.01
DEFAULT_MAX_GUIDANCE = 5.0  # RTC's clip β (Black et al., 2025)
DEFAULT_BID_SAMPLES = 16  # BID's N (Liu et al., 2024)


# ----------------------------------------------------------------------------------------------
# Executor kinds: the registry make_executor builds from.


@dataclasses.dataclass(frozen=True)
class ExecutorKind:
  """One kind of :func:`make_executor`: what it stores, how it weights a new chunk, and the
  options it accepts (with their defaults). Register a new one with :func:`register_kind`.

  Attributes:
    name: the kind's name (``make_executor(name, ...)``; :attr:`Executor.name`).
    store: ``"plan"`` (one committed plan rebuilt at each update with per-position weights)
      or ``"ensemble"`` (the last L raw chunks, averaged at their ages).
    weighting: plan kinds: ``"blend"`` (the ChunkFlow ramp, :func:`chunk_weights` of the
      ``schedule`` option) or ``"replace"`` (weight 1 on the new chunk outside the frozen
      zone). Ignored for ensembles.
    options: ``{option: default}``, each option one of :data:`OPTION_CHECKS`.
    no_overlap: whether the kind requires ``spec.O == 0``.
    doc: one line for help texts and tables.
    proposal: None, or how the received chunk is drawn (one of :data:`PROPOSALS`; see
      :attr:`Executor.proposal`).
  """

  name: str
  store: str = "plan"
  weighting: str = "replace"
  options: tuple[tuple[str, Any], ...] = ()
  no_overlap: bool = False
  doc: str = ""
  proposal: str | None = None

  def __post_init__(self):
    if self.proposal is not None and self.proposal not in PROPOSALS:
      raise ValueError(
        f"ExecutorKind.proposal must be None or one of {PROPOSALS}, got {self.proposal!r}"
      )
    if self.proposal is not None and self.store != "plan":
      raise ValueError(f"executor kind {self.name!r}: a proposal needs store='plan'")
    if self.store not in ("plan", "ensemble"):
      raise ValueError(f"ExecutorKind.store must be 'plan' or 'ensemble', got {self.store!r}")
    if self.weighting not in ("blend", "replace"):
      raise ValueError(
        f"ExecutorKind.weighting must be 'blend' or 'replace', got {self.weighting!r}"
      )
    unknown = sorted(set(self.defaults) - set(OPTION_CHECKS))
    if unknown:
      raise ValueError(
        f"executor kind {self.name!r} names unknown options {unknown}; known: "
        f"{tuple(OPTION_CHECKS)}"
      )
    if self.weighting == "blend" and "schedule" not in self.defaults:
      raise ValueError(f"executor kind {self.name!r} blends, so it needs a 'schedule' option")

  @property
  def defaults(self) -> dict[str, Any]:
    return dict(self.options)


def _as_real(name: str, value) -> float:
  if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
    raise ValueError(f"{name} must be a real number, got {value!r}")
  value = float(value)
  if not math.isfinite(value):
    raise ValueError(f"{name} must be finite, got {value!r}")
  return value


def _one_of(name: str, allowed: tuple[str, ...]):
  def check(value):
    if value not in allowed:
      raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
    return value

  return check


def _check_alpha(value) -> float:
  alpha = _as_real("alpha", value)
  if not 0.0 < alpha <= 1.0:
    raise ValueError(f"alpha (EMA weight on the new action) must be in (0, 1], got {alpha}")
  return alpha


def _check_m(value) -> float:
  m = _as_real("m", value)
  if m < 0.0:
    raise ValueError(f"m (temporal-ensemble decay) must be >= 0, got {m}")
  return m


def _check_post_filter(value):
  if value is not None and not isinstance(value, LinearFilter):
    raise ValueError(
      f"post_filter must be a cfjax.chunking.LinearFilter (cfjax.filters.causal_filter), "
      f"got {value!r}"
    )
  return value


def _check_schedule_option(value):
  check_schedule(value)
  return value


def _check_max_guidance(value) -> float:
  beta = _as_real("max_guidance", value)
  if not beta > 0.0:
    raise ValueError(f"max_guidance (RTC's guidance-weight clip β) must be > 0, got {beta}")
  return beta


def _check_num_samples(value) -> int:
  if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
    raise ValueError(f"num_samples (BID's draws per decision) must be an int >= 1, got {value!r}")
  return int(value)


def _check_num_references(value) -> int:
  if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
    raise ValueError(
      f"num_references (BID's forward-contrast references; 0: backward coherence only) must be "
      f"an int >= 0, got {value!r}"
    )
  return int(value)


PROPOSALS = ("rtc", "bid", "prefix")

# Every option an executor kind may accept: its check (returns the value to store).
OPTION_CHECKS = {
  "guidance_schedule": _one_of("guidance_schedule", flow.PREFIX_SCHEDULES),
  "max_guidance": _check_max_guidance,
  "num_samples": _check_num_samples,
  "num_references": _check_num_references,
  "schedule": _check_schedule_option,
  "blend_against": _one_of("blend_against", BLEND_AGAINST),
  "alpha": _check_alpha,
  "m": _check_m,
  "query_every": _one_of("query_every", ENSEMBLE_QUERIES),
  "post_filter": _check_post_filter,
}

KINDS: dict[str, ExecutorKind] = {}


def add_to_registry(registry: dict, entry, cls: type, caller: str, what: str):
  """``registry[entry.name] = entry``, refusing an entry not of ``cls`` and a name already
  taken (the one mechanism of :func:`register_kind` and :func:`cfjax.executors.register`)."""
  if not isinstance(entry, cls):
    raise ValueError(f"{caller} takes a {cls.__name__}, got {type(entry).__name__}")
  if entry.name in registry:
    raise ValueError(f"{what} {entry.name!r} is already registered")
  registry[entry.name] = entry
  return entry


def register_kind(kind: ExecutorKind) -> ExecutorKind:
  """Adds ``kind`` to :data:`KINDS` (refusing a name already taken); returns it."""
  return add_to_registry(KINDS, kind, ExecutorKind, "register_kind", "executor kind")


def kind_names() -> tuple[str, ...]:
  """The registered executor kinds, in registration order."""
  return tuple(KINDS)


_BLEND = (("schedule", "linear"), ("blend_against", "raw"))
for _kind in (
  ExecutorKind(
    "none", options=(("post_filter", None),), no_overlap=True, doc="raw chunks back to back"
  ),
  ExecutorKind("latest", options=(("post_filter", None),), doc="the newest chunk overrides"),
  ExecutorKind(
    "blend",
    weighting="blend",
    options=(*_BLEND, ("post_filter", None)),
    doc="ChunkFlow overlap blend",
  ),
  ExecutorKind(
    "temporal_ensemble",
    store="ensemble",
    options=(("m", DEFAULT_ENSEMBLE_M), ("query_every", "step")),
    doc="ACT's temporal ensembling",
  ),
  ExecutorKind("ema", options=(("alpha", DEFAULT_EMA_ALPHA),), doc="EMA over latest"),
  ExecutorKind(
    "rtc",
    options=(("guidance_schedule", "exp"), ("max_guidance", DEFAULT_MAX_GUIDANCE)),
    proposal="rtc",
    doc="real-time chunking: each chunk inpainted toward the plan (flow policies)",
  ),
  ExecutorKind(
    "rtc_train",
    proposal="prefix",
    doc="training-time RTC: each chunk drawn with the plan's d frozen steps given clean",
  ),
  ExecutorKind(
    "bid",
    options=(
      ("guidance_schedule", "exp"),
      ("num_samples", DEFAULT_BID_SAMPLES),
      ("num_references", 0),
    ),
    proposal="bid",
    doc="bidirectional decoding: the most coherent of N sampled chunks (with num_references "
    "> 0, also contrasted against a weaker policy's samples)",
  ),
  ExecutorKind(
    "blend_ema",
    weighting="blend",
    options=(*_BLEND, ("alpha", DEFAULT_EMA_ALPHA)),
    doc="EMA over blend (paper Table A2)",
  ),
):
  register_kind(_kind)
