"""Chunk executors (docs/design.md §1), over the chunk geometry of :mod:`cfjax.geometry`
(``ChunkSpec``, the zones, the blend weights, ``blend``, ``seam_discrepancy``: re-exported here,
so ``chunking.ChunkSpec`` and ``chunking.blend`` work as before).

Executors turn a stream of raw chunks into one executed action per control step. They share
one mechanism (see :class:`Executor`): a store of chunks with their ages, read at their ages
by ``act``; ``none``/``latest``/``blend`` keep one committed *plan* that ``update`` rebuilds from
the new chunk with per-position weights (``latest``: weight 1 on the new chunk outside the
frozen zone; ``blend``: the ChunkFlow ramp); ``temporal_ensemble`` keeps the last L raw chunks
and averages their predictions for the current step; ``ema`` and ``blend_ema`` add an
exponential post-filter on the executed action.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import chex
from flax import struct
import jax
import jax.numpy as jnp
import numpy as np

from cfjax import flow
from cfjax.executor_kinds import (  # noqa: F401  (re-exported: the chunking API)
  BLEND_AGAINST,
  DEFAULT_BID_SAMPLES,
  DEFAULT_EMA_ALPHA,
  DEFAULT_ENSEMBLE_M,
  DEFAULT_MAX_GUIDANCE,
  ENSEMBLE_QUERIES,
  ExecutorKind,
  kind_names,
  KINDS,
  LinearFilter,
  OPTION_CHECKS,
  PROPOSALS,
  register_kind,
)
from cfjax.geometry import (  # noqa: F401  (re-exported: the chunking API)
  SCHEDULES,
  ChunkSpec,
  blend,
  blend_weights,
  check_schedule,
  check_spec,
  chunk_weights,
  combine,
  editable_mask,
  frozen_mask,
  future_mask,
  seam_discrepancy,
)


# --------------------------------------------------------------------------- executors


@struct.dataclass
class ExecState:
  """Per-stream executor state (fixed shapes; a pytree). M = 1 for plan executors, L for
  ``temporal_ensemble``.

  Attributes:
    chunks: ``[M, L, A]`` stored chunks, newest first. Plan executors: slot 0 is the committed
      plan (post-blend). ``temporal_ensemble``: the last M raw chunks.
    age: ``int32[M]`` control steps each slot has been acted on since it arrived, i.e. the
      index of the slot's entry for the current step.
    valid: ``bool[M]`` slot holds a chunk.
    sync: ``bool[M]`` slot's chunk came from the synchronous first query (usable at once).
    raw: ``[L, A]`` the newest raw chunk (blend against raw; equals ``chunks[0]`` for the
      ensemble).
    num_updates: ``int32[]`` chunks received so far.
    num_acts: ``int32[]`` actions executed so far.
    last: ``[A]`` the last action before the post-filter (held when no prediction exists).
    filtered: ``[A]`` the last output of the EMA post-filter (``y_{t-1}``).
    inputs: ``[K, A]`` the linear post-filter's past inputs, newest first (K = 0 without one).
    outputs: ``[K, A]`` its past outputs, newest first.
  """

  chunks: jax.Array
  age: jax.Array
  valid: jax.Array
  sync: jax.Array
  raw: jax.Array
  num_updates: jax.Array
  num_acts: jax.Array
  last: jax.Array
  filtered: jax.Array
  inputs: jax.Array
  outputs: jax.Array


@dataclasses.dataclass(frozen=True)
class Executor:
  """A chunk executor: pure, per stream, jittable; hashable, so it can be a static argument.

  Build with :func:`make_executor`. Per stream the loop is (docs/interfaces.md)::

    for t: if t % ex.query_period == 0: state = ex.update(state, chunk)
           state, a_t = ex.act(state)

  The first update is synchronous for every executor (its chunk is usable at once, whole).

  Plan executors (``none``, ``latest``, ``blend``, ``ema``, ``blend_ema``; query_period = S).
  At query k >= 1 the new raw chunk ``c_k`` [L, A] replaces the plan by ``plan_k``, whose
  index j is absolute time ``t_k + j``; ``plan_{k-1}[S + j]`` is the old plan's entry for the
  same time:

  * frozen zone ``[0, d)``: ``plan_k[j] = plan_{k-1}[S + j]`` always. "Frozen" means these
    steps were already committed: ``c_k`` was computed from the observation at ``t_k`` but
    only arrives at ``t_k + d``, so during ``[t_k, t_k + d)`` the robot kept executing the
    previous *plan* (the post-blend actions, not ``c_{k-1}``). ``c_k[0:d]`` is discarded.
  * editable zone ``[d, O)``: ``latest`` / ``ema``: ``plan_k[j] = c_k[j]``. ``blend`` /
    ``blend_ema``: ``plan_k[j] = w_j c_k[j] + (1 - w_j) ref[S + j]`` with ``w`` from
    :func:`blend_weights` (0 at j = d rising to 1 at j = O - 1) and ``ref`` the previous raw
    chunk ``c_{k-1}`` (``blend_against="raw"``, the paper's equation, default) or the previous
    plan ``plan_{k-1}`` (``blend_against="plan"``).
  * future zone ``[O, L)``: ``plan_k[j] = c_k[j]``.

  ``act`` executes ``plan_k[0], ..., plan_k[S-1]`` (it holds ``plan[L-1]`` if called more than
  L times without an update). ``none`` is ``latest`` restricted to O = 0 (raw chunks back to
  back).

  ``temporal_ensemble`` (ACT; query_period = 1, or S with ``query_every="stride"``): the
  action at step t averages, over the stored chunks queried at ``t' > t - L``, their entry
  ``t - t'``. A chunk queried at ``t'``
  is usable from ``t' + d`` (the first, synchronous query from ``t' = 0``). Weights
  ``exp(-m i')`` with ``i' = 0`` for the OLDEST usable prediction (1 for the next, ...),
  normalised. With no usable prediction it holds the previous action.

  EMA post-filter (``ema``, ``blend_ema``): ``y_t = (1 - alpha) y_{t-1} + alpha x_t``,
  ``y_0 = x_0``, where x is the action of the ``latest`` (``ema``) or ``blend``
  (``blend_ema``) stream and ``alpha`` the weight on the NEW action (alpha = 1: no filter).

  Attributes:
    name: its kind, one of :func:`kind_names`.
    spec: chunk geometry.
    query_period: control steps between updates: ``spec.S`` (1 for ``temporal_ensemble``
      unless it queries every stride).
    weights: per-position weight on the new chunk, ``L`` floats (plan executors; frozen
      zone 0, future zone 1). Empty for ``temporal_ensemble``.
    blend_against: ``"raw"`` or ``"plan"`` (blend executors), else None (irrelevant: the
      new chunk has weight 1 outside the frozen zone).
    schedule: blend schedule (blend executors), else None.
    alpha: EMA weight on the new action, or None (no post-filter).
    m: temporal-ensemble decay, or None.
    post_filter: a causal :class:`LinearFilter` of the executed stream (``none``, ``latest``,
      ``blend``; after the stream's action, instead of an EMA), or None.
    guidance_schedule, max_guidance: RTC's soft-mask decay and guidance-weight clip (``rtc``;
      ``bid`` weighs coherence by the same mask), else None.
    num_samples: BID's draws per decision (``bid``), else None.
    num_references: BID's forward-contrast references K (``bid``): 0 scores backward coherence
      only; K >= 1 adds the contrast against a weaker policy's draws, whose params the
      sampler then needs (:class:`cfjax.heads.ContrastParams`); else None.
  """

  name: str
  spec: ChunkSpec
  query_period: int
  weights: tuple[float, ...] = ()
  blend_against: str | None = None
  schedule: str | None = None
  alpha: float | None = None
  m: float | None = None
  post_filter: LinearFilter | None = None
  guidance_schedule: str | None = None
  max_guidance: float | None = None
  num_samples: int | None = None
  num_references: int | None = None

  @property
  def is_ensemble(self) -> bool:
    return KINDS[self.name].store == "ensemble"

  @property
  def proposal(self) -> str | None:
    """How the chunk this executor receives is drawn: None (the policy's own draw), ``"rtc"``
    (inpainted toward :meth:`guide`'s target, a flow policy), ``"prefix"`` (a flow policy's
    draw with the target's first d positions given clean: training-time RTC) or ``"bid"``
    (the most coherent of ``num_samples`` draws); ``cfjax.heads.draw_for`` reads it."""
    return KINDS[self.name].proposal

  def guide(self, state: ExecState) -> tuple[jax.Array, jax.Array]:
    """What a proposal executor hands the sampler at a query: ``(target [L, A], weights
    [L])``, the previous plan at the new chunk's positions (``plan[age + j]``, the age being
    S at a query) and RTC's soft mask (:func:`cfjax.flow.prefix_weights`: 1 on the frozen d,
    decaying over the overlap, 0 beyond it), all 0 before the first chunk."""
    self._check_state(state)
    spec = self.spec
    j = jnp.arange(spec.L)
    idx = state.age[0] + j
    target = state.chunks[0, jnp.clip(idx, 0, spec.L - 1)]
    schedule = self.guidance_schedule or "exp"
    weights = flow.prefix_weights(spec.L, spec.d, spec.O, schedule).astype(state.chunks.dtype)
    weights = jnp.where((idx < spec.L) & (state.num_updates > 0), weights, 0.0)
    return target, weights

  @property
  def contrasts(self) -> bool:
    """Whether the draw needs a weaker policy's params too (BID's forward contrast)."""
    return bool(self.num_references)

  @property
  def num_slots(self) -> int:
    """M, the number of stored chunks."""
    return self.spec.L if self.is_ensemble else 1

  def config(self) -> dict[str, Any]:
    """JSON-friendly description (name, geometry and the options in effect)."""
    out = {
      "name": self.name,
      "L": self.spec.L,
      "O": self.spec.O,
      "d": self.spec.d,
      "query_period": self.query_period,
    }
    for key in (
      "blend_against",
      "schedule",
      "alpha",
      "m",
      "guidance_schedule",
      "max_guidance",
      "num_samples",
      "num_references",
    ):
      if getattr(self, key) is not None:
        out[key] = getattr(self, key)
    if not self.num_references:  # backward-only BID: the description it had before K existed
      out.pop("num_references", None)
    if self.post_filter is not None:
      out["post_filter"] = self.post_filter.name
    return out

  def init(self, action_size: int, dtype=jnp.float32) -> ExecState:
    """Empty per-stream state for actions of size ``action_size``."""
    if (
      isinstance(action_size, bool)
      or not isinstance(action_size, (int, np.integer))
      or action_size < 1
    ):
      raise ValueError(f"action_size must be a positive int, got {action_size!r}")
    m, length, a = self.num_slots, self.spec.L, int(action_size)
    zeros_a = jnp.zeros((a,), dtype)
    return ExecState(
      chunks=jnp.zeros((m, length, a), dtype),
      age=jnp.zeros((m,), jnp.int32),
      valid=jnp.zeros((m,), bool),
      sync=jnp.zeros((m,), bool),
      raw=jnp.zeros((length, a), dtype),
      num_updates=jnp.zeros((), jnp.int32),
      num_acts=jnp.zeros((), jnp.int32),
      last=zeros_a,
      filtered=zeros_a,
      inputs=jnp.zeros((self._filter_order, a), dtype),
      outputs=jnp.zeros((self._filter_order, a), dtype),
    )

  @property
  def _filter_order(self) -> int:
    return 0 if self.post_filter is None else self.post_filter.order

  def _check_state(self, state: ExecState) -> None:
    if not isinstance(state, ExecState):
      raise ValueError(
        f"state must be an ExecState from {self.name}.init, got {type(state).__name__}"
      )
    shape = tuple(state.chunks.shape)
    if len(shape) != 3 or shape[:2] != (self.num_slots, self.spec.L):
      raise ValueError(
        f"state.chunks must have shape [{self.num_slots}, {self.spec.L}, A] "
        f"for executor {self.name!r}, got {shape}"
      )
    chex.assert_shape([state.age, state.valid, state.sync], (self.num_slots,))
    chex.assert_shape([state.last, state.filtered], shape[2:])

  def update(self, state: ExecState, chunk: jax.Array) -> ExecState:
    """A new raw chunk ``[L, A]`` arrives (the first one included)."""
    self._check_state(state)
    action_size = state.chunks.shape[-1]
    if tuple(np.shape(chunk)) != (self.spec.L, action_size):
      raise ValueError(
        f"chunk must have shape [L={self.spec.L}, A={action_size}], got {tuple(np.shape(chunk))}"
      )
    chunk = jnp.asarray(chunk, state.chunks.dtype)
    first = state.num_updates == 0
    if self.is_ensemble:
      # Push the new chunk into slot 0; the oldest slot falls off.
      new_state = state.replace(
        chunks=jnp.concatenate([chunk[None], state.chunks[:-1]], axis=0),
        age=jnp.concatenate([jnp.zeros((1,), jnp.int32), state.age[:-1]]),
        valid=jnp.concatenate([jnp.ones((1,), bool), state.valid[:-1]]),
        sync=jnp.concatenate([first[None], state.sync[:-1]]),
      )
    else:
      prev_plan = state.chunks[0]
      ref = state.raw if self.blend_against == "raw" else prev_plan
      plan = combine(ref, chunk, np.asarray(self.weights, np.float32), self.spec, prev_plan)
      plan = jnp.where(first, chunk, plan)
      new_state = state.replace(
        chunks=plan[None],
        age=jnp.zeros((1,), jnp.int32),
        valid=jnp.ones((1,), bool),
        sync=first[None],
      )
    return new_state.replace(raw=chunk, num_updates=state.num_updates + 1)

  def _ensemble_action(self, state: ExecState) -> jax.Array:
    length = self.spec.L
    idx = jnp.clip(state.age, 0, length - 1)
    preds = state.chunks[jnp.arange(self.num_slots), idx]  # [M, A]
    usable = state.valid & (state.age < length) & ((state.age >= self.spec.d) | state.sync)
    # i' = number of usable predictions older than this one (0 for the oldest).
    older = usable[None, :] & (state.age[None, :] > state.age[:, None])  # [M, M]
    rank = jnp.sum(older, axis=1).astype(preds.dtype)
    w = jnp.where(usable, jnp.exp(-self.m * rank), 0.0).astype(preds.dtype)
    total = jnp.sum(w)
    mean = jnp.sum(w[:, None] * preds, axis=0) / jnp.where(total > 0, total, 1.0)
    return jnp.where(total > 0, mean, state.last)

  def act(self, state: ExecState) -> tuple[ExecState, jax.Array]:
    """Executed action ``[A]`` for this control step; advances the state one step."""
    self._check_state(state)
    if self.is_ensemble:
      x = self._ensemble_action(state)
    else:
      x = state.chunks[0, jnp.clip(state.age[0], 0, self.spec.L - 1)]
    if self.post_filter is not None:
      state, y = self._linear_filter(state, x)
    elif self.alpha is None:
      y = x
    else:
      # y_0 = x_0: the filter starts from the first executed action.
      smoothed = (1.0 - self.alpha) * state.filtered + self.alpha * x
      y = jnp.where(state.num_acts > 0, smoothed, x)
    new_state = state.replace(age=state.age + 1, num_acts=state.num_acts + 1, last=x, filtered=y)
    return new_state, y

  def _linear_filter(self, state: ExecState, x: jax.Array) -> tuple[ExecState, jax.Array]:
    """One step of :attr:`post_filter`; histories start at ``x_0`` (steady state)."""
    filt, k = self.post_filter, self._filter_order
    first = state.num_acts == 0
    xs = jnp.where(first, jnp.broadcast_to(x, (k,) + x.shape), state.inputs)
    ys = jnp.where(first, jnp.broadcast_to(x, (k,) + x.shape), state.outputs)
    b = np.asarray(filt.b, np.float32)
    y = b[0] * x + jnp.tensordot(b[1:], xs[: len(b) - 1], axes=1)
    if filt.a:
      y = y - jnp.tensordot(np.asarray(filt.a, np.float32), ys[: len(filt.a)], axes=1)
    y = y.astype(x.dtype)
    state = state.replace(
      inputs=jnp.concatenate([x[None], xs[:-1]]), outputs=jnp.concatenate([y[None], ys[:-1]])
    )
    return state, y


def make_executor(name: str, spec: ChunkSpec, **options) -> Executor:
  """Builds an executor of the registered kind ``name`` (see :class:`Executor` for the exact
  semantics of each).

  The option defaults are the paper's (``blend_against="raw"``, its blend equation);
  :func:`cfjax.executors.build` builds the run's executors with the recipe's options.

  Args:
    name: one of :func:`kind_names`: ``none`` (raw chunks back to back; requires O = 0),
      ``latest`` (newest chunk overrides), ``blend`` (ChunkFlow overlap blend),
      ``temporal_ensemble`` (ACT), ``ema`` (EMA over ``latest``), ``blend_ema`` (EMA over
      ``blend``; paper Table A2).
    spec: chunk geometry.
    **options: those of the kind (:attr:`ExecutorKind.options`): ``schedule`` in
      ``SCHEDULES`` (default ``"linear"``), ``blend_against`` in ``BLEND_AGAINST`` (default
      ``"raw"``, the paper's equation), ``alpha`` in (0, 1], the EMA weight on the NEW action
      (default 0.3), ``m >= 0`` (temporal_ensemble; default 0.01, ACT's), ``query_every`` in
      ``ENSEMBLE_QUERIES`` (temporal_ensemble): ``"step"`` (default, ACT: a new chunk every
      control step) or ``"stride"`` (a new chunk every S steps, the plan executors' query
      rate: the like-for-like ensemble at equal policy calls), ``post_filter`` (none, latest,
      blend): a causal :class:`LinearFilter` run online on the executed stream
      (``cfjax.filters.causal_filter``: the paper's filter table, closed loop).

  Returns:
    A frozen, hashable :class:`Executor`.
  """
  if name not in KINDS:
    raise ValueError(f"unknown executor {name!r}; allowed: {kind_names()}")
  check_spec(spec)
  kind = KINDS[name]
  allowed = kind.defaults
  unknown = sorted(set(options) - set(allowed))
  if unknown:
    raise ValueError(
      f"executor {name!r} got unknown options {unknown}; allowed: "
      f"{tuple(sorted(allowed)) or 'none'}"
    )
  if kind.no_overlap and spec.O != 0:
    raise ValueError(
      f"executor {name!r} requires spec.O == 0, got O={spec.O}; use 'latest' "
      f"for overlapping chunks or a spec with O = 0"
    )
  opts = {key: OPTION_CHECKS[key](value) for key, value in {**allowed, **options}.items()}
  if opts.get("num_references", 0) > opts.get("num_samples", 0):
    raise ValueError(
      f"executor {name!r}: num_references={opts['num_references']} must be <= "
      f"num_samples={opts['num_samples']} (the references are among the draws)"
    )
  query_every = opts.pop("query_every", None)
  fields = {key: value for key, value in opts.items() if value is not None}
  if kind.store == "ensemble":
    period = 1 if query_every == "step" else spec.S
    return Executor(name=name, spec=spec, query_period=period, **fields)
  if kind.weighting == "blend":
    weights = chunk_weights(spec, fields["schedule"])
  else:  # Weight 1 on the new chunk outside the frozen zone (which reads the old plan).
    weights = np.where(frozen_mask(spec), 0.0, 1.0).astype(np.float32)
  return Executor(
    name=name, spec=spec, query_period=spec.S, weights=tuple(float(w) for w in weights), **fields
  )


def num_queries(executor: Executor, num_steps: int) -> int:
  """Policy queries the per-stream loop makes in ``num_steps`` control steps."""
  return -(-num_steps // executor.query_period)


def execute_chunks(executor: Executor, chunks: jax.Array, num_steps: int) -> jax.Array:
  """Runs the per-stream executor loop over a fixed chunk sequence.

  Chunk k is fed at the k-th query time ``k * query_period``; one flat ``lax.scan`` over
  control steps with the update under ``lax.cond``. Jit with ``static_argnums=(0, 2)``.

  Args:
    executor: from :func:`make_executor`.
    chunks: ``[K, L, A]`` raw chunks, ``K >= ceil(num_steps / query_period)``.
    num_steps: control steps to run (T).

  Returns:
    ``[T, A]`` executed actions.
  """
  if not isinstance(executor, Executor):
    raise ValueError(f"executor must come from make_executor, got {type(executor).__name__}")
  if isinstance(num_steps, bool) or not isinstance(num_steps, (int, np.integer)) or num_steps < 0:
    raise ValueError(f"num_steps must be a non-negative int, got {num_steps!r}")
  spec = executor.spec
  shape = tuple(np.shape(chunks))
  if len(shape) != 3 or shape[1] != spec.L:
    raise ValueError(f"chunks must have shape [K, L={spec.L}, A], got {shape}")
  needed = num_queries(executor, int(num_steps))
  if shape[0] < needed:
    raise ValueError(
      f"executor {executor.name!r} (query_period={executor.query_period}) needs "
      f"K >= {needed} chunks for num_steps={num_steps}, got K={shape[0]}"
    )
  chunks = jnp.asarray(chunks)
  if not jnp.issubdtype(chunks.dtype, jnp.floating):
    chunks = chunks.astype(jnp.float32)
  period = executor.query_period

  def step(state, t):
    state = jax.lax.cond(
      t % period == 0, lambda s: executor.update(s, chunks[t // period]), lambda s: s, state
    )
    return executor.act(state)

  state = executor.init(shape[2], chunks.dtype)
  _, actions = jax.lax.scan(step, state, jnp.arange(int(num_steps), dtype=jnp.int32))
  return actions


def prediction_ages(executor: Executor, num_steps: int) -> np.ndarray:
  """Age of the predictions each executed action is made of, per control step ``[T]``.

  Every executor's action is a weighted average of raw chunk entries with weights summing to
  one (blend, ensemble, EMA alike), so feeding chunks whose every entry is their own query time
  ``t_k`` makes the executed action the weighted mean query time; ``t`` minus it is the mean
  number of control steps between the observation a prediction was made from and the step
  that executes it (0 = a prediction from this step's observation). With the inference delay
  ``d`` a chunk still counts from its query time ``t_k``, when its observation was taken.

  Example (hand-derived in the tests): ``none`` at L = 10 gives ``t mod 10``; ``blend``
  against the raw chunk at L = 10, O = 8 (S = 2) weights the new chunk 0 and 1/7 on its two
  steps, so ages alternate 2 and 3 - 1/7 after the first chunk.
  """
  period = executor.query_period
  num_chunks = num_queries(executor, int(num_steps))
  times = (np.arange(num_chunks, dtype=np.float64) * period).astype(np.float32)
  chunks = np.broadcast_to(times[:, None, None], (num_chunks, executor.spec.L, 1))
  executed = np.asarray(
    jax.jit(execute_chunks, static_argnums=(0, 2))(executor, jnp.asarray(chunks), int(num_steps))
  )[:, 0]
  return np.arange(int(num_steps), dtype=np.float64) - executed.astype(np.float64)
