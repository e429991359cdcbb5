"""Losses of the supervised and AWAC stages (DESIGN.md §2-§3; paper Eqs. L_cont, L_bdry,
loss_qv, adv_weight, L_AWAC, loss_total).

Conventions (one for the whole module):

* Per-example functions take ONE chunk (or one pair of chunks) and are vmapped at the call
  site; each ``*_batch`` wrapper does that vmap and averages over the batch.
* A per-chunk term is a *sum* over the chunk's valid time steps and action dimensions, as the
  paper writes L_cont, L_bdry and L_AWAC (``Σ_t``). The BC terms follow the same rule (the
  chunk's negative log-likelihood, not a per-step mean), so BC, AWAC and the regularizers keep
  the same relative scale from one stage to the next. Batch reductions are plain means over
  examples (``E[.]`` in the paper); critic losses are masked means over transitions.
* Masks are 1 for valid entries and 0 for padding (bool or float). A difference (TV,
  curvature) counts only where all the entries it touches are valid. Masked means return 0 for
  an all-zero mask, with finite gradients.
* Aggregating losses return ``(loss, metrics)`` with flat ``"group/name"`` keys.
* Shape errors raise :class:`ShapeError`, a ``ValueError`` (project rule) that is also an
  ``AssertionError`` (what ``chex`` raises), naming the argument and the expected shape.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any, Callable

from cfjax import _platform  # noqa: F401  (sets XLA_FLAGS before jax is imported)

import chex
import jax
import jax.numpy as jnp

from cfjax.chunking import ChunkSpec, seam_discrepancy  # δ_k[j] = c_k[j] - c_{k-1}[j+S]

# Paper defaults (DESIGN.md §2).
LAMBDA_TV = 0.005
LAMBDA_D2 = 0.005
LAMBDA_B = 0.03
LAMBDA_PRIOR = 2e-4

# Leaf names that count as weights for the L1 prior when ``kernels_only`` is on: Dense/Conv/
# Einsum kernels. Biases, LayerNorm scales/offsets and any free log-std parameter are left out
# (pulling a log-std towards 0 would pull the std towards 1), and so are embedding tables: a
# token embedding only gets gradient when its token matters, so under Adam the prior's constant
# sign gradient dominates it and drives it to 0 at the learning rate. On arm_insert that erased
# the instruction (the colour word; measured in docs/design.md §8).
WEIGHT_LEAF_NAMES = ("kernel",)

BC_KINDS = ("nll", "mse")

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
_HALF_LOG_2PI_E = 0.5 * math.log(2.0 * math.pi * math.e)

Metrics = dict[str, jax.Array]


# ----------------------------------------------------------------------------------------------
# Checks and helpers.


class ShapeError(ValueError, AssertionError):
  """Bad array shape or rank; a ValueError that ``except AssertionError`` (chex) also catches."""


def _expect(fn_name: str, what: str, assertion: Callable[..., Any], *args, **kwargs) -> None:
  """Runs a chex assertion; re-raises its failure as a ShapeError naming the argument."""
  try:
    assertion(*args, **kwargs)
  except AssertionError as err:
    raise ShapeError(f"{fn_name}: {what}. ({err})") from None


def _chunk_and_mask(fn_name: str, chunk: jax.Array, mask: jax.Array, name: str = "chunk"):
  """Checks ``chunk [L, A]`` and ``mask [L]``."""
  _expect(fn_name, f"{name} must be [L, A], got shape {jnp.shape(chunk)}",
          chex.assert_rank, chunk, 2)
  _expect(fn_name, f"mask must be [L] = [{jnp.shape(chunk)[0]}], got shape {jnp.shape(mask)}",
          chex.assert_shape, mask, (jnp.shape(chunk)[0],))


def _same_shape(fn_name: str, names: tuple[str, ...], arrays: tuple[jax.Array, ...]) -> None:
  shapes = ", ".join(f"{n}={tuple(jnp.shape(a))}" for n, a in zip(names, arrays))
  _expect(fn_name, f"{', '.join(names)} must have the same shape, got {shapes}",
          chex.assert_equal_shape, list(arrays))


def _check_real(fn_name: str, name: str, value, *, low=None, high=None, low_open=False) -> None:
  """Validates a Python number against a range; traced values pass through unchecked."""
  if isinstance(value, bool) or not isinstance(value, numbers.Real):
    if hasattr(value, "shape") and hasattr(value, "dtype"):  # jax/numpy arrays, tracers
      return
    raise ValueError(f"{fn_name}: {name} must be a real number, got {value!r}")
  if math.isnan(value):
    raise ValueError(f"{fn_name}: {name} must not be NaN")
  if low is not None and (value <= low if low_open else value < low):
    raise ValueError(f"{fn_name}: {name} must be {'>' if low_open else '>='} {low}, got {value}")
  if high is not None and value > high:
    raise ValueError(f"{fn_name}: {name} must be <= {high}, got {value}")


def _check_spec(fn_name: str, spec) -> None:
  if not isinstance(spec, ChunkSpec):
    raise ValueError(f"{fn_name}: spec must be a cfjax.chunking.ChunkSpec, got {spec!r}")


def _fmask(mask: jax.Array, like: jax.Array) -> jax.Array:
  return jnp.asarray(mask).astype(jnp.result_type(like, jnp.float32))


def _left_mask(fn_name: str, x: jax.Array, mask: jax.Array) -> jax.Array:
  """``mask`` as float, reshaped to broadcast against ``x`` from the left."""
  if tuple(jnp.shape(x))[:jnp.ndim(mask)] != tuple(jnp.shape(mask)):
    raise ShapeError(f"{fn_name}: mask shape {tuple(jnp.shape(mask))} must be a leading part "
                     f"of the value shape {tuple(jnp.shape(x))}")
  m = _fmask(mask, x)
  return jnp.broadcast_to(m.reshape(m.shape + (1,) * (jnp.ndim(x) - m.ndim)), jnp.shape(x))


def masked_sum(x: jax.Array, mask: jax.Array) -> jax.Array:
  """``Σ x·mask``; ``mask`` broadcasts against ``x`` from the left ([L] against [L, A]).

  Masked-out entries are dropped with ``where``, so inf/NaN in padded values never reach the
  sum; an upstream op that produced them may still back-propagate NaN, so keep padding finite.
  """
  m = _left_mask("masked_sum", x, mask)
  return jnp.sum(jnp.where(m > 0, x * m, 0.0))


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
  """Mean of ``x`` over the entries where ``mask`` > 0, weighted by ``mask``; 0 if none.

  Args:
    x: values ``[N, ...]``.
    mask: weights ``[N]`` or ``x.shape`` (bool or float); broadcast from the left, so a mask
      ``[L]`` against ``x [L, A]`` averages over the valid steps of the per-entry values (each
      step counts ``A`` times).

  Returns:
    scalar; exactly 0 (with zero gradients) when the mask is all zero.
  """
  m = _left_mask("masked_mean", x, mask)
  den = jnp.sum(m)
  safe_den = jnp.where(den > 0, den, 1.0)
  return jnp.where(den > 0, jnp.sum(jnp.where(m > 0, x * m, 0.0)) / safe_den, 0.0)


def _batch(per_example: Callable[..., tuple[jax.Array, Metrics]], *arrays) -> tuple[
    jax.Array, Metrics]:
  """vmaps a per-example ``(loss, metrics)`` function over axis 0 and averages over the batch."""
  losses, metrics = jax.vmap(per_example)(*arrays)
  return jnp.mean(losses), {k: jnp.mean(v) for k, v in metrics.items()}


def _batch_dim(fn_name: str, names: tuple[str, ...], arrays: tuple[jax.Array, ...],
               ranks: tuple[int, ...]) -> None:
  for n, a, r in zip(names, arrays, ranks):
    _expect(fn_name, f"{n} must have rank {r} (leading batch axis), got shape {jnp.shape(a)}",
            chex.assert_rank, a, r)
  sizes = {n: jnp.shape(a)[0] for n, a in zip(names, arrays)}
  if len(set(sizes.values())) > 1:
    raise ShapeError(f"{fn_name}: batch sizes differ: {sizes}")


# ----------------------------------------------------------------------------------------------
# Gaussian chunk head: likelihood, MSE, KL, entropy.


def gaussian_log_prob(mean: jax.Array, log_std: jax.Array, x: jax.Array) -> jax.Array:
  """Per-step log-density of ``x`` under a diagonal Gaussian, summed over action dims.

  Args:
    mean: ``[L, A]``.
    log_std: ``[L, A]`` (natural log of the standard deviation; not clipped here).
    x: ``[L, A]``.

  Returns:
    ``[L]``: ``Σ_a log N(x[j, a]; mean[j, a], exp(log_std[j, a])²)``.
  """
  _expect("gaussian_log_prob", f"mean must be [L, A], got shape {jnp.shape(mean)}",
          chex.assert_rank, mean, 2)
  _same_shape("gaussian_log_prob", ("mean", "log_std", "x"), (mean, log_std, x))
  z = (x - mean) * jnp.exp(-log_std)
  return jnp.sum(-0.5 * jnp.square(z) - log_std - _HALF_LOG_2PI, axis=-1)


def gaussian_nll(mean: jax.Array, log_std: jax.Array, target: jax.Array,
                 mask: jax.Array) -> jax.Array:
  """Negative log-likelihood of an expert chunk, summed over valid steps and action dims.

  Args:
    mean, log_std, target: ``[L, A]``.
    mask: ``[L]``, 0 on padded steps.

  Returns:
    scalar ``-Σ_{j valid} Σ_a log N(target[j, a]; mean[j, a], σ[j, a]²)``.
  """
  _chunk_and_mask("gaussian_nll", mean, mask, "mean")
  _same_shape("gaussian_nll", ("mean", "log_std", "target"), (mean, log_std, target))
  return -masked_sum(gaussian_log_prob(mean, log_std, target), mask)


def squared_error(mean: jax.Array, target: jax.Array, mask: jax.Array) -> jax.Array:
  """Squared error of the mean chunk, summed over valid steps and action dims.

  Args:
    mean, target: ``[L, A]``.
    mask: ``[L]``.

  Returns:
    scalar ``Σ_{j valid} ||mean[j] - target[j]||²`` (the BC "mse" kind; divide by the number
    of valid entries for a per-entry MSE, reported as ``bc/mse_per_entry``).
  """
  _chunk_and_mask("squared_error", mean, mask, "mean")
  _same_shape("squared_error", ("mean", "target"), (mean, target))
  return masked_sum(jnp.square(mean - target), mask)


def gaussian_kl(mean: jax.Array, log_std: jax.Array, mean_old: jax.Array,
                log_std_old: jax.Array, mask: jax.Array) -> jax.Array:
  """Closed-form ``KL(π || π_old)`` of two diagonal Gaussian chunks, summed over valid entries.

  Per entry: ``log(σ_old/σ) + (σ² + (μ - μ_old)²) / (2 σ_old²) - 1/2``. The old policy is
  stop-gradiented (it is a fixed anchor).

  Args:
    mean, log_std: current policy ``[L, A]``.
    mean_old, log_std_old: old policy ``[L, A]``.
    mask: ``[L]``.

  Returns:
    scalar, >= 0.
  """
  _chunk_and_mask("gaussian_kl", mean, mask, "mean")
  _same_shape("gaussian_kl", ("mean", "log_std", "mean_old", "log_std_old"),
              (mean, log_std, mean_old, log_std_old))
  mean_old = jax.lax.stop_gradient(mean_old)
  log_std_old = jax.lax.stop_gradient(log_std_old)
  var_ratio = jnp.exp(2.0 * (log_std - log_std_old))
  mahal = jnp.square(mean - mean_old) * jnp.exp(-2.0 * log_std_old)
  kl = log_std_old - log_std + 0.5 * (var_ratio + mahal) - 0.5
  return masked_sum(kl, mask)


def gaussian_entropy(log_std: jax.Array, mask: jax.Array) -> jax.Array:
  """Differential entropy of a diagonal Gaussian chunk, summed over valid entries.

  Args:
    log_std: ``[L, A]``.
    mask: ``[L]``.

  Returns:
    scalar ``Σ_{j valid} Σ_a (½ log(2πe) + log σ[j, a])``.
  """
  _chunk_and_mask("gaussian_entropy", log_std, mask, "log_std")
  return masked_sum(log_std + _HALF_LOG_2PI_E, mask)


def bc_loss(mean: jax.Array, log_std: jax.Array, target: jax.Array, mask: jax.Array, *,
            kind: str = "nll") -> tuple[jax.Array, Metrics]:
  """Behaviour-cloning loss of one expert chunk (DESIGN.md §2 L_BC).

  Args:
    mean, log_std, target: ``[L, A]``.
    mask: ``[L]``.
    kind: ``"nll"`` (Gaussian NLL, :func:`gaussian_nll`) or ``"mse"`` (summed squared error of
      the mean, :func:`squared_error`; ``log_std`` gets no gradient).

  Returns:
    ``(loss, metrics)``: ``bc/nll``, ``bc/sq_err``, ``bc/mse_per_entry``, ``bc/log_std_mean``.
  """
  if kind not in BC_KINDS:
    raise ValueError(f"bc_loss: kind must be one of {BC_KINDS}, got {kind!r}")
  nll = gaussian_nll(mean, log_std, target, mask)
  sq_err = squared_error(mean, target, mask)
  metrics = {
      "bc/nll": nll,
      "bc/sq_err": sq_err,
      "bc/mse_per_entry": masked_mean(jnp.square(mean - target), mask),
      "bc/log_std_mean": masked_mean(log_std, mask),
  }
  return (nll if kind == "nll" else sq_err), metrics


def bc_loss_batch(mean: jax.Array, log_std: jax.Array, target: jax.Array, mask: jax.Array, *,
                  kind: str = "nll") -> tuple[jax.Array, Metrics]:
  """:func:`bc_loss` over a batch: ``mean, log_std, target [B, L, A]``, ``mask [B, L]``."""
  _batch_dim("bc_loss_batch", ("mean", "log_std", "target", "mask"),
             (mean, log_std, target, mask), (3, 3, 3, 2))
  return _batch(lambda m, s, t, k: bc_loss(m, s, t, k, kind=kind), mean, log_std, target, mask)


# ----------------------------------------------------------------------------------------------
# Continuity (L_cont) and seam (L_bdry).


def tv_l1(chunk: jax.Array, mask: jax.Array) -> jax.Array:
  """First-order total variation ``Σ_{j>=1} ||c[j] - c[j-1]||_1`` over valid differences.

  Args:
    chunk: ``[L, A]``.
    mask: ``[L]``; difference j counts iff ``mask[j]`` and ``mask[j-1]``.

  Returns:
    scalar (0 for L < 2).
  """
  _chunk_and_mask("tv_l1", chunk, mask)
  m = _fmask(mask, chunk)
  diff = chunk[1:] - chunk[:-1]
  return masked_sum(jnp.abs(diff), m[1:] * m[:-1])


def curvature(chunk: jax.Array, mask: jax.Array) -> jax.Array:
  """Second-order penalty ``Σ_{j>=2} ||c[j] - 2c[j-1] + c[j-2]||²`` over valid differences.

  Args:
    chunk: ``[L, A]``.
    mask: ``[L]``; difference j counts iff ``mask[j]``, ``mask[j-1]`` and ``mask[j-2]``.

  Returns:
    scalar (0 for L < 3).
  """
  _chunk_and_mask("curvature", chunk, mask)
  m = _fmask(mask, chunk)
  d2 = chunk[2:] - 2.0 * chunk[1:-1] + chunk[:-2]
  return masked_sum(jnp.square(d2), m[2:] * m[1:-1] * m[:-2])


def continuity_loss(chunk: jax.Array, mask: jax.Array, lambda_tv: float = LAMBDA_TV,
                    lambda_d2: float = LAMBDA_D2) -> tuple[jax.Array, Metrics]:
  """``L_cont = λ_TV tv_l1(c) + λ_D2 curvature(c)`` of one raw chunk.

  Args:
    chunk: ``[L, A]``.
    mask: ``[L]``.
    lambda_tv, lambda_d2: weights (>= 0 when given as Python numbers).

  Returns:
    ``(loss, metrics)``: ``cont/loss``, ``cont/tv_l1``, ``cont/curvature`` (unweighted sums).
  """
  _check_real("continuity_loss", "lambda_tv", lambda_tv, low=0.0)
  _check_real("continuity_loss", "lambda_d2", lambda_d2, low=0.0)
  tv = tv_l1(chunk, mask)
  d2 = curvature(chunk, mask)
  loss = lambda_tv * tv + lambda_d2 * d2
  return loss, {"cont/loss": loss, "cont/tv_l1": tv, "cont/curvature": d2}


def continuity_loss_batch(chunk: jax.Array, mask: jax.Array, lambda_tv: float = LAMBDA_TV,
                          lambda_d2: float = LAMBDA_D2) -> tuple[jax.Array, Metrics]:
  """:func:`continuity_loss` over a batch: ``chunk [B, L, A]``, ``mask [B, L]``."""
  _batch_dim("continuity_loss_batch", ("chunk", "mask"), (chunk, mask), (3, 2))
  return _batch(lambda c, m: continuity_loss(c, m, lambda_tv, lambda_d2), chunk, mask)


def seam_sq_error(prev_chunk: jax.Array, new_chunk: jax.Array, spec: ChunkSpec,
                  mask: jax.Array | None = None, *,
                  stop_gradient_prev: bool = True) -> jax.Array:
  """Unweighted seam term ``Σ_{j<O, valid} ||c_k[j] - sg(c_{k-1}[j+S])||²``.

  Args:
    prev_chunk: ``c_{k-1}`` ``[L, A]``.
    new_chunk: ``c_k`` ``[L, A]``.
    spec: chunk geometry.
    mask: ``[L]`` over the NEW chunk's positions (time ``t_k + j`` valid); only ``j < O`` is
      read. ``None`` means all valid. Pass 0s where there is no previous chunk.
    stop_gradient_prev: True (default, DESIGN.md §2): the older chunk is a fixed target; False:
      both chunks take gradient.

  Returns:
    scalar (0 when O = 0).
  """
  _check_spec("seam_sq_error", spec)
  if mask is None:
    mask = jnp.ones((spec.L,), jnp.float32)
  _chunk_and_mask("seam_sq_error", new_chunk, mask, "new_chunk")
  if stop_gradient_prev:
    prev_chunk = jax.lax.stop_gradient(prev_chunk)
  delta = seam_discrepancy(prev_chunk, new_chunk, spec)
  return masked_sum(jnp.square(delta), _fmask(mask, new_chunk)[:spec.O])


def seam_loss(prev_chunk: jax.Array, new_chunk: jax.Array, spec: ChunkSpec,
              mask: jax.Array | None = None, *, lambda_b: float = LAMBDA_B,
              stop_gradient_prev: bool = True) -> tuple[jax.Array, Metrics]:
  """``L_bdry = λ_B Σ_{j<O} ||c_k[j] - sg(c_{k-1}[j+S])||²`` for one pair of raw chunks.

  Args: as :func:`seam_sq_error`, plus ``lambda_b`` (>= 0).

  Returns:
    ``(loss, metrics)``: ``seam/loss``, ``seam/sq_err`` (unweighted sum), ``seam/jump_l2``
    (mean of ``||δ[j]||_2`` over valid overlap positions: the Bjump of this pair).
  """
  _check_real("seam_loss", "lambda_b", lambda_b, low=0.0)
  sq = seam_sq_error(prev_chunk, new_chunk, spec, mask, stop_gradient_prev=stop_gradient_prev)
  if mask is None:
    mask = jnp.ones((spec.L,), jnp.float32)
  delta = seam_discrepancy(jax.lax.stop_gradient(prev_chunk), jax.lax.stop_gradient(new_chunk),
                           spec)
  # The metric is stop-gradiented; the +tiny keeps sqrt's derivative at 0 finite regardless.
  jump = jnp.sqrt(jnp.sum(jnp.square(delta), axis=-1) + 1e-30)  # [O]
  loss = lambda_b * sq
  return loss, {"seam/loss": loss, "seam/sq_err": sq,
                "seam/jump_l2": masked_mean(jump, _fmask(mask, new_chunk)[:spec.O])}


def seam_loss_batch(prev_chunk: jax.Array, new_chunk: jax.Array, spec: ChunkSpec,
                    mask: jax.Array | None = None, *, lambda_b: float = LAMBDA_B,
                    stop_gradient_prev: bool = True) -> tuple[jax.Array, Metrics]:
  """:func:`seam_loss` over a batch: chunks ``[B, L, A]``, ``mask [B, L]`` (or None)."""
  if mask is None:
    mask = jnp.ones(jnp.shape(new_chunk)[:2], jnp.float32)
  _batch_dim("seam_loss_batch", ("prev_chunk", "new_chunk", "mask"),
             (prev_chunk, new_chunk, mask), (3, 3, 2))
  return _batch(lambda p, n, m: seam_loss(p, n, spec, m, lambda_b=lambda_b,
                                          stop_gradient_prev=stop_gradient_prev),
                prev_chunk, new_chunk, mask)


# ----------------------------------------------------------------------------------------------
# Supervised objective L_sup = L_BC + L_cont + L_bdry on a pair of consecutive windows.


@dataclasses.dataclass(frozen=True)
class SupervisedLossConfig:
  """Weights of ``L_sup`` (DESIGN.md §2); frozen and hashable (a static jit argument).

  Attributes:
    bc_kind: ``"nll"`` or ``"mse"`` (see :func:`bc_loss`).
    lambda_tv, lambda_d2, lambda_b: paper defaults 0.005, 0.005, 0.03.
    stop_gradient_prev: seam target ``sg(c_{k-1})`` (default) or gradient to both chunks.
    train_prev: the previous window is a demonstration window too: when True its BC and
      continuity terms are averaged with the new window's (so the loss keeps a one-window
      scale); when False only the new window gets BC and continuity terms.
  """

  bc_kind: str = "nll"
  lambda_tv: float = LAMBDA_TV
  lambda_d2: float = LAMBDA_D2
  lambda_b: float = LAMBDA_B
  stop_gradient_prev: bool = True
  train_prev: bool = True

  def __post_init__(self):
    if self.bc_kind not in BC_KINDS:
      raise ValueError(f"SupervisedLossConfig.bc_kind must be one of {BC_KINDS}, "
                       f"got {self.bc_kind!r}")
    for name in ("lambda_tv", "lambda_d2", "lambda_b"):
      _check_real("SupervisedLossConfig", name, getattr(self, name), low=0.0)
    for name in ("stop_gradient_prev", "train_prev"):
      if not isinstance(getattr(self, name), bool):
        raise ValueError(f"SupervisedLossConfig.{name} must be a bool, "
                         f"got {getattr(self, name)!r}")


def supervised_loss(mean_prev: jax.Array, log_std_prev: jax.Array, target_prev: jax.Array,
                    mask_prev: jax.Array, mean: jax.Array, log_std: jax.Array,
                    target: jax.Array, mask: jax.Array, spec: ChunkSpec,
                    config: SupervisedLossConfig = SupervisedLossConfig()
                    ) -> tuple[jax.Array, Metrics]:
  """``L_sup`` of one pair of consecutive windows (start times ``t - S`` and ``t``).

  The raw predicted chunks are the Gaussian means. The seam term compares ``mean[j]`` with
  ``mean_prev[j+S]``, valid where both windows are valid at that time.

  Args:
    mean_prev, log_std_prev, target_prev: window k-1 ``[L, A]``.
    mask_prev: ``[L]``.
    mean, log_std, target: window k ``[L, A]``.
    mask: ``[L]``.
    spec: chunk geometry.
    config: weights and switches.

  Returns:
    ``(loss, metrics)``: ``sup/loss`` plus the ``bc/*``, ``cont/*`` (new window) and
    ``seam/*`` metrics.
  """
  _check_spec("supervised_loss", spec)
  if not isinstance(config, SupervisedLossConfig):
    raise ValueError(f"supervised_loss: config must be a SupervisedLossConfig, got {config!r}")
  _chunk_and_mask("supervised_loss", mean, mask, "mean")
  _chunk_and_mask("supervised_loss", mean_prev, mask_prev, "mean_prev")
  _same_shape("supervised_loss", ("mean_prev", "mean"), (mean_prev, mean))
  bc, metrics = bc_loss(mean, log_std, target, mask, kind=config.bc_kind)
  cont, cont_metrics = continuity_loss(mean, mask, config.lambda_tv, config.lambda_d2)
  metrics.update(cont_metrics)
  if config.train_prev:
    bc_prev, _ = bc_loss(mean_prev, log_std_prev, target_prev, mask_prev, kind=config.bc_kind)
    cont_prev, _ = continuity_loss(mean_prev, mask_prev, config.lambda_tv, config.lambda_d2)
    bc = 0.5 * (bc + bc_prev)
    cont = 0.5 * (cont + cont_prev)
  m_new = _fmask(mask, mean)
  m_prev_shifted = jnp.concatenate(
      [_fmask(mask_prev, mean)[spec.S:], jnp.zeros((spec.S,), m_new.dtype)])
  seam, seam_metrics = seam_loss(mean_prev, mean, spec, m_new * m_prev_shifted,
                                 lambda_b=config.lambda_b,
                                 stop_gradient_prev=config.stop_gradient_prev)
  metrics.update(seam_metrics)
  loss = bc + cont + seam
  metrics["sup/bc"] = bc
  metrics["sup/cont"] = cont
  metrics["sup/loss"] = loss
  return loss, metrics


def supervised_loss_batch(mean_prev: jax.Array, log_std_prev: jax.Array,
                          target_prev: jax.Array, mask_prev: jax.Array, mean: jax.Array,
                          log_std: jax.Array, target: jax.Array, mask: jax.Array,
                          spec: ChunkSpec, config: SupervisedLossConfig = SupervisedLossConfig()
                          ) -> tuple[jax.Array, Metrics]:
  """:func:`supervised_loss` over a batch: chunks ``[B, L, A]``, masks ``[B, L]``."""
  arrays = (mean_prev, log_std_prev, target_prev, mask_prev, mean, log_std, target, mask)
  _batch_dim("supervised_loss_batch", ("mean_prev", "log_std_prev", "target_prev", "mask_prev",
                                       "mean", "log_std", "target", "mask"),
             arrays, (3, 3, 3, 2, 3, 3, 3, 2))
  return _batch(lambda *a: supervised_loss(*a, spec, config), *arrays)


# ----------------------------------------------------------------------------------------------
# AWAC: advantage weights, actor loss, critics.


def advantage_weights(advantage: jax.Array, *, temperature: float, w_max: float) -> jax.Array:
  """``w = clip(exp(max(0, A) / τ), 1, w_max)`` (paper Eq. adv_weight), stop-gradiented.

  Computed as ``exp(min(max(0, A)/τ, log w_max))``: the same values, without overflow.

  Args:
    advantage: any shape.
    temperature: τ > 0.
    w_max: >= 1.

  Returns:
    weights of ``advantage``'s shape, in ``[1, w_max]``.
  """
  _check_real("advantage_weights", "temperature", temperature, low=0.0, low_open=True)
  _check_real("advantage_weights", "w_max", w_max, low=1.0)
  advantage = jax.lax.stop_gradient(advantage)
  log_w = jnp.minimum(jnp.maximum(advantage, 0.0) / temperature, jnp.log(w_max))
  return jax.lax.stop_gradient(jnp.clip(jnp.exp(log_w), 1.0, w_max))


def awac_actor_loss(mean: jax.Array, log_std: jax.Array, actions: jax.Array,
                    weights: jax.Array, mask: jax.Array) -> tuple[jax.Array, Metrics]:
  """``L_AWAC = -Σ_{t executed} w_t log π(ã_t | s_t)`` for one chunk (paper Eq. L_AWAC).

  Args:
    mean, log_std: the chunk's Gaussian ``[L, A]`` (position j is time ``t_k + j``).
    actions: executed (post-blend) actions ``ã`` at the same positions ``[L, A]``.
    weights: advantage weights ``[L]`` (:func:`advantage_weights`); stop-gradiented here too.
    mask: ``[L]``, 1 on the positions whose executed action is imitated (every valid position,
      or only the S the chunk committed: ``cfjax.awac.AWACConfig.likelihood_positions``).

  Returns:
    ``(loss, metrics)``: ``awac/actor_loss``, ``awac/log_prob`` and ``awac/weight_mean``
    (masked means over executed positions).
  """
  _chunk_and_mask("awac_actor_loss", mean, mask, "mean")
  _same_shape("awac_actor_loss", ("mean", "log_std", "actions"), (mean, log_std, actions))
  _expect("awac_actor_loss", f"weights must be [L] = [{jnp.shape(mean)[0]}], got shape "
          f"{jnp.shape(weights)}", chex.assert_shape, weights, (jnp.shape(mean)[0],))
  weights = jax.lax.stop_gradient(weights)
  log_prob = gaussian_log_prob(mean, log_std, actions)
  loss = -masked_sum(weights * log_prob, mask)
  return loss, {"awac/actor_loss": loss, "awac/log_prob": masked_mean(log_prob, mask),
                "awac/weight_mean": masked_mean(weights, mask)}


def awac_actor_loss_batch(mean: jax.Array, log_std: jax.Array, actions: jax.Array,
                          weights: jax.Array, mask: jax.Array) -> tuple[jax.Array, Metrics]:
  """:func:`awac_actor_loss` over a batch: ``[B, L, A]`` arrays, ``weights, mask [B, L]``."""
  _batch_dim("awac_actor_loss_batch", ("mean", "log_std", "actions", "weights", "mask"),
             (mean, log_std, actions, weights, mask), (3, 3, 3, 2, 2))
  return _batch(awac_actor_loss, mean, log_std, actions, weights, mask)


def expectile_weight(u: jax.Array, expectile: float) -> jax.Array:
  """``ρ_τe(u) = |τ_e - 1{u < 0}|`` elementwise."""
  _check_real("expectile_weight", "expectile", expectile, low=0.0, high=1.0)
  return jnp.abs(expectile - (u < 0).astype(jnp.result_type(u, jnp.float32)))


def _critic_mask(fn_name: str, mask, ref: jax.Array) -> jax.Array:
  if mask is None:
    return jnp.ones(jnp.shape(ref), jnp.float32)
  _expect(fn_name, f"mask must be [B] = {tuple(jnp.shape(ref))}, got shape {jnp.shape(mask)}",
          chex.assert_shape, mask, jnp.shape(ref))
  return mask


def _heads(fn_name: str, q: jax.Array, ref_name: str, ref: jax.Array) -> jax.Array:
  """Returns ``q`` as ``[H, B]``; ``q`` is ``[B]`` (one head) or ``[H, B]`` (H heads)."""
  _expect(fn_name, f"{ref_name} must be [B], got shape {jnp.shape(ref)}",
          chex.assert_rank, ref, 1)
  _expect(fn_name, f"q must be [B] or [H, B], got shape {jnp.shape(q)}",
          chex.assert_rank, q, {1, 2})
  q2 = q[None] if jnp.ndim(q) == 1 else q
  if jnp.shape(q2)[1] != jnp.shape(ref)[0]:
    raise ShapeError(f"{fn_name}: q has batch size {jnp.shape(q2)[1]} (shape {jnp.shape(q)}), "
                     f"{ref_name} has {jnp.shape(ref)[0]}")
  return q2


def value_loss(q: jax.Array, v: jax.Array, *, expectile: float = 0.7,
               mask: jax.Array | None = None) -> tuple[jax.Array, Metrics]:
  """Expectile value loss ``L_V = E[|τ_e - 1{A<0}| A²]``, ``A = sg(Q(s,ã)) - V(s)``.

  Q is a stop-gradiented target here (this loss trains V only). With several Q heads the
  minimum over heads is used (clipped double-Q, the usual IQL practice).

  Args:
    q: ``[B]`` or ``[H, B]`` (H critic heads, e.g. twin target Qs).
    v: ``[B]``.
    expectile: τ_e in [0, 1]; 0.5 is the mean, larger values lean towards the max.
    mask: optional ``[B]`` transition weights (0 = padding); masked mean, 0 if all zero.

  Returns:
    ``(loss, metrics)``: ``value/loss``, ``value/v_mean``, ``value/adv_mean``.
  """
  q_heads = _heads("value_loss", q, "v", v)
  mask = _critic_mask("value_loss", mask, v)
  q_min = jax.lax.stop_gradient(jnp.min(q_heads, axis=0))
  adv = q_min - v
  loss = masked_mean(expectile_weight(adv, expectile) * jnp.square(adv), mask)
  return loss, {"value/loss": loss, "value/v_mean": masked_mean(v, mask),
                "value/adv_mean": masked_mean(adv, mask)}


def td_target(reward: jax.Array, done: jax.Array, next_v: jax.Array, *,
              discount: float) -> jax.Array:
  """``sg(r + γ (1 - done) V(s'))``; ``done`` is 1 only where s' is terminal (no bootstrap).

  A time-limit truncation is not terminal: pass done = 0 there. Shapes ``[B]``.
  """
  _check_real("td_target", "discount", discount, low=0.0, high=1.0)
  _same_shape("td_target", ("reward", "done", "next_v"), (reward, done, next_v))
  done = jnp.asarray(done).astype(jnp.result_type(reward, jnp.float32))
  return jax.lax.stop_gradient(reward + discount * (1.0 - done) * next_v)


def q_loss(q: jax.Array, reward: jax.Array, done: jax.Array, next_v: jax.Array, *,
           discount: float = 0.99, mask: jax.Array | None = None) -> tuple[jax.Array, Metrics]:
  """TD loss ``L_Q = E[Σ_h (Q_h(s,ã) - sg(r + γ (1-done) V(s')))²]`` (paper Eq. loss_qv).

  Every head regresses to the same target; the per-head squared errors are summed (as in
  IQL's twin-Q critic loss) and averaged over transitions.

  Args:
    q: ``[B]`` or ``[H, B]``.
    reward, done, next_v: ``[B]`` (``next_v`` = V(s'), from the value net or its target).
    discount: γ in [0, 1].
    mask: optional ``[B]`` transition weights; masked mean, 0 if all zero.

  Returns:
    ``(loss, metrics)``: ``critic/q_loss``, ``critic/q_mean``, ``critic/target_mean``.
  """
  q_heads = _heads("q_loss", q, "reward", reward)
  target = td_target(reward, done, next_v, discount=discount)
  mask = _critic_mask("q_loss", mask, reward)
  per_transition = jnp.sum(jnp.square(q_heads - target[None]), axis=0)
  loss = masked_mean(per_transition, mask)
  return loss, {"critic/q_loss": loss, "critic/q_mean": masked_mean(jnp.mean(q_heads, 0), mask),
                "critic/target_mean": masked_mean(target, mask)}


# ----------------------------------------------------------------------------------------------
# The AWAC policy objective L_total (paper Eq. loss_total) and the L1 parameter prior.


@dataclasses.dataclass(frozen=True)
class AWACLossConfig:
  """Coefficients of the AWAC stage (DESIGN.md §3); frozen and hashable.

  The paper gives no values for τ, w_max, β, λ_H, τ_e or γ; the defaults are ours: IQL's
  inverse temperature 3 (τ = 1/3) and weight clip 100, a light KL anchor, no entropy bonus
  unless asked, expectile 0.7, γ = 0.99.

  Attributes:
    temperature: τ > 0 of the advantage weights.
    w_max: weight clip >= 1.
    lambda_tv, lambda_d2, lambda_b: the supervised regularizers, kept during fine-tuning.
    beta_kl: β >= 0 on ``KL(π_θ || π_old)``.
    lambda_h: λ_H >= 0 on the entropy bonus.
    expectile: τ_e in [0, 1] for :func:`value_loss`.
    discount: γ in [0, 1] for :func:`q_loss`.
    stop_gradient_prev: seam target ``sg(c_{k-1})`` (paper) or gradient to both.
  """

  temperature: float = 1.0 / 3.0
  w_max: float = 100.0
  lambda_tv: float = LAMBDA_TV
  lambda_d2: float = LAMBDA_D2
  lambda_b: float = LAMBDA_B
  beta_kl: float = 0.01
  lambda_h: float = 0.0
  expectile: float = 0.7
  discount: float = 0.99
  stop_gradient_prev: bool = True

  def __post_init__(self):
    _check_real("AWACLossConfig", "temperature", self.temperature, low=0.0, low_open=True)
    _check_real("AWACLossConfig", "w_max", self.w_max, low=1.0)
    for name in ("lambda_tv", "lambda_d2", "lambda_b", "beta_kl", "lambda_h"):
      _check_real("AWACLossConfig", name, getattr(self, name), low=0.0)
    _check_real("AWACLossConfig", "expectile", self.expectile, low=0.0, high=1.0)
    _check_real("AWACLossConfig", "discount", self.discount, low=0.0, high=1.0)
    if not isinstance(self.stop_gradient_prev, bool):
      raise ValueError(f"AWACLossConfig.stop_gradient_prev must be a bool, "
                       f"got {self.stop_gradient_prev!r}")


def awac_policy_loss(mean: jax.Array, log_std: jax.Array, actions: jax.Array,
                     advantages: jax.Array, exec_mask: jax.Array, chunk_mask: jax.Array,
                     prev_chunk: jax.Array, seam_mask: jax.Array, mean_old: jax.Array,
                     log_std_old: jax.Array, spec: ChunkSpec,
                     config: AWACLossConfig = AWACLossConfig()) -> tuple[jax.Array, Metrics]:
  """``L_total = L_AWAC + L_cont+bdry + β KL(π||π_old) - λ_H H(π)`` for one chunk.

  Args:
    mean, log_std: the current policy's chunk ``[L, A]`` from decision state ``s_{t_k}``.
    actions: executed actions ``ã`` at the chunk's positions ``[L, A]``.
    advantages: ``A(s_t, ã_t)`` per position ``[L]`` (weights via :func:`advantage_weights`).
    exec_mask: ``[L]`` executed positions (the AWAC term).
    chunk_mask: ``[L]`` valid positions (continuity, KL, entropy).
    prev_chunk: raw previous chunk ``c_{k-1}`` ``[L, A]`` (the seam target).
    seam_mask: ``[L]`` over the new chunk's positions; 0 where there is no previous chunk.
    mean_old, log_std_old: the old (anchor) policy's chunk ``[L, A]``.
    spec: chunk geometry.
    config: coefficients.

  Returns:
    ``(loss, metrics)``: ``awac/loss``, ``awac/kl``, ``awac/entropy``,
    ``awac/weight_clip_frac`` plus the ``awac/*`` actor, ``cont/*`` and ``seam/*`` metrics.
  """
  _check_spec("awac_policy_loss", spec)
  if not isinstance(config, AWACLossConfig):
    raise ValueError(f"awac_policy_loss: config must be an AWACLossConfig, got {config!r}")
  _chunk_and_mask("awac_policy_loss", mean, chunk_mask, "mean")
  _expect("awac_policy_loss", f"advantages must be [L] = [{jnp.shape(mean)[0]}], got shape "
          f"{jnp.shape(advantages)}", chex.assert_shape, advantages, (jnp.shape(mean)[0],))
  weights = advantage_weights(advantages, temperature=config.temperature, w_max=config.w_max)
  actor, metrics = awac_actor_loss(mean, log_std, actions, weights, exec_mask)
  cont, cont_metrics = continuity_loss(mean, chunk_mask, config.lambda_tv, config.lambda_d2)
  seam, seam_metrics = seam_loss(prev_chunk, mean, spec, seam_mask, lambda_b=config.lambda_b,
                                 stop_gradient_prev=config.stop_gradient_prev)
  kl = gaussian_kl(mean, log_std, mean_old, log_std_old, chunk_mask)
  entropy = gaussian_entropy(log_std, chunk_mask)
  loss = actor + cont + seam + config.beta_kl * kl - config.lambda_h * entropy
  clipped = (jnp.maximum(jax.lax.stop_gradient(advantages), 0.0) / config.temperature
             >= math.log(config.w_max)).astype(jnp.float32)
  metrics.update(cont_metrics)
  metrics.update(seam_metrics)
  metrics.update({"awac/loss": loss, "awac/kl": kl, "awac/entropy": entropy,
                  "awac/weight_clip_frac": masked_mean(clipped, exec_mask)})
  return loss, metrics


def awac_policy_loss_batch(mean: jax.Array, log_std: jax.Array, actions: jax.Array,
                           advantages: jax.Array, exec_mask: jax.Array, chunk_mask: jax.Array,
                           prev_chunk: jax.Array, seam_mask: jax.Array, mean_old: jax.Array,
                           log_std_old: jax.Array, spec: ChunkSpec,
                           config: AWACLossConfig = AWACLossConfig()
                           ) -> tuple[jax.Array, Metrics]:
  """:func:`awac_policy_loss` over a batch: ``[B, L, A]`` chunks, ``[B, L]`` masks/advantages."""
  arrays = (mean, log_std, actions, advantages, exec_mask, chunk_mask, prev_chunk, seam_mask,
            mean_old, log_std_old)
  _batch_dim("awac_policy_loss_batch",
             ("mean", "log_std", "actions", "advantages", "exec_mask", "chunk_mask",
              "prev_chunk", "seam_mask", "mean_old", "log_std_old"),
             arrays, (3, 3, 3, 2, 2, 2, 3, 2, 3, 3))
  return _batch(lambda *a: awac_policy_loss(*a, spec, config), *arrays)


def _leaf_name(path) -> str | None:
  if not path:
    return None
  entry = path[-1]
  for attr in ("key", "name"):
    if hasattr(entry, attr):
      return str(getattr(entry, attr))
  return None


def l1_prior(params: Any, coef: float = LAMBDA_PRIOR, *,
             kernels_only: bool = True) -> tuple[jax.Array, Metrics]:
  """The "sparsity prior" ``λ Σ|θ|`` (our reading of the paper: an L1 penalty on parameters).

  Args:
    params: a pytree of arrays (e.g. flax ``params``).
    coef: λ >= 0 (paper default 2e-4).
    kernels_only: True (default): only leaves named in :data:`WEIGHT_LEAF_NAMES`
      (``kernel``) count; biases, embeddings, norm scales and free log-std parameters are
      left out. False: every leaf counts.

  Returns:
    ``(loss, metrics)``: ``prior/loss``, ``prior/l1_norm`` (unweighted), ``prior/num_params``
    (number of penalised entries). A pytree without matching leaves gives 0.
  """
  _check_real("l1_prior", "coef", coef, low=0.0)
  leaves = jax.tree_util.tree_flatten_with_path(params)[0]
  if kernels_only:
    leaves = [(p, x) for p, x in leaves if _leaf_name(p) in WEIGHT_LEAF_NAMES]
  norm = sum((jnp.sum(jnp.abs(x)) for _, x in leaves), jnp.zeros((), jnp.float32))
  count = sum(int(jnp.size(x)) for _, x in leaves)
  loss = coef * norm
  return loss, {"prior/loss": loss, "prior/l1_norm": norm,
                "prior/num_params": jnp.asarray(count, jnp.float32)}
