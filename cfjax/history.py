"""Training-time history corruption and scheduled sampling (paper Eq. history_dropout,
docs/design.md §2).

Per history entry i = 1..p of one example: with probability q the entry (the whole action
vector) becomes 0, otherwise it gets Gaussian noise ``N(0, σ² I)``; then it is mixed with the
policy's own (stop-gradiented) prediction for that step, ``(1-α)·entry + α·sg(â)``, where a
prediction covers the step (α = 0 elsewhere). Padding entries stay exactly zero. Test time uses
clean executed actions, so nothing here runs at evaluation.

Written for ONE example with its own key; :func:`corrupt_history_batch` vmaps it with one key
per example.
"""

from __future__ import annotations

import dataclasses

from cfjax import _platform  # noqa: F401  (sets XLA_FLAGS before jax is imported)

import chex
import jax
import jax.numpy as jnp

from cfjax.loss_checks import ShapeError, check_real, expect


def _check_history(fn_name: str, history, valid, prediction, prediction_valid, batched: bool):
  lead = "B, " if batched else ""
  rank = 3 if batched else 2
  expect(
    fn_name,
    f"history must be [{lead}p, A], got shape {jnp.shape(history)}",
    chex.assert_rank,
    history,
    rank,
  )
  shape = jnp.shape(history)
  expect(
    fn_name,
    f"valid must be [{lead}p] = {shape[:-1]}, got shape {jnp.shape(valid)}",
    chex.assert_shape,
    valid,
    shape[:-1],
  )
  if prediction is None:
    if prediction_valid is not None:
      raise ValueError(
        f"{fn_name}: prediction_valid given without prediction; pass both or neither"
      )
    return
  expect(
    fn_name,
    f"prediction must be [{lead}p, A] = {shape}, got shape {jnp.shape(prediction)}",
    chex.assert_shape,
    prediction,
    shape,
  )
  if prediction_valid is not None:
    expect(
      fn_name,
      f"prediction_valid must be [{lead}p] = {shape[:-1]}, got shape {jnp.shape(prediction_valid)}",
      chex.assert_shape,
      prediction_valid,
      shape[:-1],
    )


def _check_rates(fn_name: str, q, sigma, alpha) -> None:
  check_real(fn_name, "q", q, low=0.0, high=1.0)
  check_real(fn_name, "sigma", sigma, low=0.0)
  check_real(fn_name, "alpha", alpha, low=0.0, high=1.0)


def corrupt_history(
  key: jax.Array,
  history: jax.Array,
  valid: jax.Array,
  prediction: jax.Array | None = None,
  prediction_valid: jax.Array | None = None,
  *,
  q: float | jax.Array,
  sigma: float | jax.Array,
  alpha: float | jax.Array,
) -> jax.Array:
  """Corrupts one example's executed-action history (paper Eq. history_dropout).

  Args:
    key: this example's PRNG key.
    history: clean executed actions ``ā`` ``[p, A]`` (oldest first).
    valid: ``[p]``, 0 on padding before the episode start.
    prediction: the policy's own predictions ``â`` for the same steps ``[p, A]`` (from the EMA
      actor's previous chunk); stop-gradiented. ``None``: nothing is covered (α unused).
    prediction_valid: ``[p]``, 1 where a prediction covers the step; ``None`` with a
      prediction means every step is covered.
    q: drop probability in [0, 1] (per entry: the whole action vector is zeroed).
    sigma: noise standard deviation >= 0.
    alpha: scheduled-sampling ratio in [0, 1] (e.g. :func:`alpha_schedule` of the step).
    q, sigma and alpha may be traced scalars; they are range-checked only as Python numbers.

  Returns:
    corrupted history ``[p, A]``, same dtype; exactly 0 where ``valid`` is 0.
  """
  _check_history("corrupt_history", history, valid, prediction, prediction_valid, False)
  _check_rates("corrupt_history", q, sigma, alpha)
  p, _ = jnp.shape(history)
  dtype = jnp.result_type(history, jnp.float32)
  key_drop, key_noise = jax.random.split(key)
  keep = jax.random.uniform(key_drop, (p,)) >= q  # P(keep) = 1 - q; q = 1 drops everything
  noise = sigma * jax.random.normal(key_noise, jnp.shape(history), dtype)
  entry = jnp.where(keep[:, None], history + noise, 0.0)
  if prediction is not None:
    covered = (
      jnp.ones((p,), dtype)
      if prediction_valid is None
      else jnp.asarray(prediction_valid).astype(dtype)
    )
    a = jnp.asarray(alpha, dtype) * covered[:, None]  # [p, 1]; α = 0 where nothing covers
    entry = (1.0 - a) * entry + a * jax.lax.stop_gradient(prediction)
  valid_f = jnp.asarray(valid).astype(dtype)
  return jnp.where(valid_f[:, None] > 0, entry, 0.0).astype(history.dtype)


def corrupt_history_batch(
  key: jax.Array,
  history: jax.Array,
  valid: jax.Array,
  prediction: jax.Array | None = None,
  prediction_valid: jax.Array | None = None,
  *,
  q: float | jax.Array,
  sigma: float | jax.Array,
  alpha: float | jax.Array,
) -> jax.Array:
  """:func:`corrupt_history` vmapped with one key per example.

  Args:
    key: one PRNG key, split into ``B`` per-example keys.
    history: ``[B, p, A]``; valid ``[B, p]``; prediction ``[B, p, A]`` or None;
      prediction_valid ``[B, p]`` or None.
    q, sigma, alpha: scalars shared by the batch.

  Returns:
    ``[B, p, A]``.
  """
  _check_history("corrupt_history_batch", history, valid, prediction, prediction_valid, True)
  _check_rates("corrupt_history_batch", q, sigma, alpha)
  keys = jax.random.split(key, jnp.shape(history)[0])

  def one(k, h, v, pr, pv):
    return corrupt_history(k, h, v, pr, pv, q=q, sigma=sigma, alpha=alpha)

  return jax.vmap(one)(keys, history, valid, prediction, prediction_valid)


def alpha_schedule(
  step: int | jax.Array, *, warmup_steps: int, ramp_steps: int, alpha_max: float
) -> jax.Array:
  """Scheduled-sampling ratio: 0 during warm-up, a linear ramp, then ``alpha_max``.

  ``α(step) = α_max · clip((step - warmup_steps) / ramp_steps, 0, 1)``; with
  ``ramp_steps = 0`` it jumps to α_max at ``step = warmup_steps``. Jittable in ``step``.

  Args:
    step: training step (Python int or traced int/float scalar).
    warmup_steps: steps with α = 0 (>= 0).
    ramp_steps: length of the linear ramp (>= 0).
    alpha_max: final ratio in [0, 1].

  Returns:
    float32 scalar.
  """
  _check_steps("alpha_schedule", warmup_steps, ramp_steps)
  check_real("alpha_schedule", "alpha_max", alpha_max, low=0.0, high=1.0)
  expect(
    "alpha_schedule",
    f"step must be a scalar, got shape {jnp.shape(step)}",
    chex.assert_rank,
    jnp.asarray(step),
    0,
  )
  step = jnp.asarray(step, jnp.float32)
  if ramp_steps == 0:
    frac = (step >= warmup_steps).astype(jnp.float32)
  else:
    frac = jnp.clip((step - warmup_steps) / ramp_steps, 0.0, 1.0)
  return jnp.float32(alpha_max) * frac


def _check_steps(fn_name: str, warmup_steps, ramp_steps) -> None:
  for name, value in (("warmup_steps", warmup_steps), ("ramp_steps", ramp_steps)):
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
      raise ValueError(f"{fn_name}: {name} must be a non-negative int, got {value!r}")


@dataclasses.dataclass(frozen=True)
class HistoryConfig:
  """History corruption settings the trainer passes around; frozen and hashable.

  Its defaults are the paper's where it gives one and generic otherwise; the recommended
  recipe is built by :mod:`cfjax.config` (the table in docs/design.md §9).

  The paper gives no values; the defaults are ours (actions normalised to about [-1, 1]).

  Attributes:
    q: drop probability per history entry, in [0, 1].
    sigma: Gaussian noise std >= 0.
    alpha_max: final scheduled-sampling ratio, in [0, 1].
    warmup_steps: steps with α = 0 (>= 0).
    ramp_steps: linear ramp length (>= 0).
  """

  q: float = 0.1
  sigma: float = 0.05
  alpha_max: float = 0.25
  warmup_steps: int = 2000
  ramp_steps: int = 8000

  def __post_init__(self):
    for name in ("q", "sigma", "alpha_max"):
      value = getattr(self, name)
      if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"HistoryConfig.{name} must be a Python number, got {value!r}")
    check_real("HistoryConfig", "q", self.q, low=0.0, high=1.0)
    check_real("HistoryConfig", "sigma", self.sigma, low=0.0)
    check_real("HistoryConfig", "alpha_max", self.alpha_max, low=0.0, high=1.0)
    _check_steps("HistoryConfig", self.warmup_steps, self.ramp_steps)

  def alpha(self, step: int | jax.Array) -> jax.Array:
    """:func:`alpha_schedule` at ``step`` with this config."""
    return alpha_schedule(
      step, warmup_steps=self.warmup_steps, ramp_steps=self.ramp_steps, alpha_max=self.alpha_max
    )

  def corrupt_batch(
    self,
    key: jax.Array,
    step: int | jax.Array,
    history: jax.Array,
    valid: jax.Array,
    prediction: jax.Array | None = None,
    prediction_valid: jax.Array | None = None,
  ) -> jax.Array:
    """:func:`corrupt_history_batch` with this config's q, σ and α(step); ``[B, p, A]``."""
    return corrupt_history_batch(
      key,
      history,
      valid,
      prediction,
      prediction_valid,
      q=self.q,
      sigma=self.sigma,
      alpha=self.alpha(step),
    )


__all__ = [
  "HistoryConfig",
  "ShapeError",
  "alpha_schedule",
  "corrupt_history",
  "corrupt_history_batch",
]
