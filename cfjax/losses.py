"""Losses of the supervised stage (docs/design.md §2; paper Eqs. L_cont, L_bdry) and the Gaussian
likelihood terms AWAC shares (its own losses: :mod:`cfjax.rl_losses`).

Conventions (one for the whole module):

* Per-example functions take ONE chunk (or one pair of chunks) and are vmapped at the call
  site; each ``*_batch`` wrapper does that vmap and averages over the batch.
* A per-chunk term is a *sum* over the chunk's valid time steps and action dimensions, as the
  paper writes L_cont, L_bdry and L_AWAC (``Σ_t``). The BC terms follow the same rule (the
  chunk's negative log-likelihood, not a per-step mean), so BC, AWAC and the regularizers keep
  the same relative scale from one stage to the next. Batch reductions are plain means over
  examples (``E[.]`` in the paper); critic losses are masked means over transitions.
* Units: the functions are unit-free; the BC and AWAC stages pass chunks in the policy's
  normalised action units (:func:`cfjax.normalization.normalized_actions`, docs/design.md §2), so
  the λ's weigh unit-variance actions and no dimension dominates by its raw scale.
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
from typing import Any

from cfjax import _platform  # noqa: F401  (sets XLA_FLAGS before jax is imported)

import chex
import jax
import jax.numpy as jnp

from cfjax import loss_checks as checks
from cfjax.chunking import ChunkSpec, seam_discrepancy  # δ_k[j] = c_k[j] - c_{k-1}[j+S]

# Paper defaults (docs/design.md §2).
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
# Modules whose kernels the prior leaves alone: the Gaussian head's log-std layer. Under
# ``mse`` it gets no other gradient, so the prior alone would drive it to 0 (a constant σ for
# AWAC to start from); under the likelihoods it is the noise model, not the function the
# sparsity prior is about.
PRIOR_EXCLUDED_MODULES = ("log_std",)

BC_KINDS = ("nll", "mse", "beta_nll")
BETA_NLL_DEFAULT = 0.5  # Seitzer et al. (2022)'s recommended β

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
_HALF_LOG_2PI_E = 0.5 * math.log(2.0 * math.pi * math.e)

# The masked reductions and the shape error are part of this module's API (defined with the
# other checks in cfjax.loss_checks).
from cfjax.loss_checks import Metrics, ShapeError, masked_mean, masked_sum  # noqa: E402,F401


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
  checks.expect(
    "gaussian_log_prob",
    f"mean must be [L, A], got shape {jnp.shape(mean)}",
    chex.assert_rank,
    mean,
    2,
  )
  checks.same_shape("gaussian_log_prob", ("mean", "log_std", "x"), (mean, log_std, x))
  return -jnp.sum(_entry_nll(mean, log_std, x), axis=-1)


def _entry_nll(mean: jax.Array, log_std: jax.Array, x: jax.Array) -> jax.Array:
  """``-log N(x; mean, exp(log_std)²)`` per entry (same shape as the inputs)."""
  z = (x - mean) * jnp.exp(-log_std)
  return 0.5 * jnp.square(z) + log_std + _HALF_LOG_2PI


def gaussian_nll(
  mean: jax.Array, log_std: jax.Array, target: jax.Array, mask: jax.Array
) -> jax.Array:
  """Negative log-likelihood of an expert chunk, summed over valid steps and action dims.

  Args:
    mean, log_std, target: ``[L, A]``.
    mask: ``[L]``, 0 on padded steps.

  Returns:
    scalar ``-Σ_{j valid} Σ_a log N(target[j, a]; mean[j, a], σ[j, a]²)``.
  """
  checks.chunk_and_mask("gaussian_nll", mean, mask, "mean")
  checks.same_shape("gaussian_nll", ("mean", "log_std", "target"), (mean, log_std, target))
  return -masked_sum(gaussian_log_prob(mean, log_std, target), mask)


def beta_gaussian_nll(
  mean: jax.Array, log_std: jax.Array, target: jax.Array, mask: jax.Array, beta: float
) -> jax.Array:
  """β-NLL (Seitzer et al., 2022): each entry's NLL weighted by ``sg(σ^(2β))``, summed.

  ``Σ_{j valid} Σ_a sg(σ[j,a]^(2β)) · (½ z² + log σ + ½ log 2π)``, ``z = (target - mean)/σ``.
  Its gradients are the NLL's times ``σ^(2β)``: ``∂/∂mean = -σ^(2β-2) (target - mean)`` and
  ``∂/∂log σ = σ^(2β) (1 - z²)``. β = 0 is :func:`gaussian_nll`; β = 1 gives the mean the
  squared error's gradient (halved) while σ is still learned. σ must be in normalised action
  units (docs/design.md §2): the weight is not scale-free.

  Args:
    mean, log_std, target: ``[L, A]``.
    mask: ``[L]``.
    beta: β in [0, 1].

  Returns:
    scalar.
  """
  checks.chunk_and_mask("beta_gaussian_nll", mean, mask, "mean")
  checks.same_shape("beta_gaussian_nll", ("mean", "log_std", "target"), (mean, log_std, target))
  checks.check_real("beta_gaussian_nll", "beta", beta, low=0.0, high=1.0)
  weight = jax.lax.stop_gradient(jnp.exp(2.0 * beta * log_std))
  return masked_sum(jnp.sum(weight * _entry_nll(mean, log_std, target), axis=-1), mask)


def squared_error(mean: jax.Array, target: jax.Array, mask: jax.Array) -> jax.Array:
  """Squared error of the mean chunk, summed over valid steps and action dims.

  Args:
    mean, target: ``[L, A]``.
    mask: ``[L]``.

  Returns:
    scalar ``Σ_{j valid} ||mean[j] - target[j]||²`` (the BC "mse" kind; divide by the number
    of valid entries for a per-entry MSE, reported as ``bc/mse_per_entry``).
  """
  checks.chunk_and_mask("squared_error", mean, mask, "mean")
  checks.same_shape("squared_error", ("mean", "target"), (mean, target))
  return masked_sum(jnp.square(mean - target), mask)


def gaussian_kl(
  mean: jax.Array, log_std: jax.Array, mean_old: jax.Array, log_std_old: jax.Array, mask: jax.Array
) -> jax.Array:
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
  checks.chunk_and_mask("gaussian_kl", mean, mask, "mean")
  checks.same_shape(
    "gaussian_kl",
    ("mean", "log_std", "mean_old", "log_std_old"),
    (mean, log_std, mean_old, log_std_old),
  )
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
  checks.chunk_and_mask("gaussian_entropy", log_std, mask, "log_std")
  return masked_sum(log_std + _HALF_LOG_2PI_E, mask)


def bc_loss(
  mean: jax.Array,
  log_std: jax.Array,
  target: jax.Array,
  mask: jax.Array,
  *,
  kind: str = "nll",
  beta: float = BETA_NLL_DEFAULT,
) -> tuple[jax.Array, Metrics]:
  """Behaviour-cloning loss of one expert chunk (docs/design.md §2 L_BC).

  Args:
    mean, log_std, target: ``[L, A]`` (normalised action units in the BC stage).
    mask: ``[L]``.
    kind: ``"nll"`` (Gaussian NLL, :func:`gaussian_nll`), ``"mse"`` (summed squared error of
      the mean, :func:`squared_error`; ``log_std`` gets no gradient) or ``"beta_nll"``
      (:func:`beta_gaussian_nll` with ``beta``).
    beta: β of ``"beta_nll"`` (unused otherwise).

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
  if kind == "beta_nll":
    return beta_gaussian_nll(mean, log_std, target, mask, beta), metrics
  return (nll if kind == "nll" else sq_err), metrics


def bc_loss_batch(
  mean: jax.Array,
  log_std: jax.Array,
  target: jax.Array,
  mask: jax.Array,
  *,
  kind: str = "nll",
  beta: float = BETA_NLL_DEFAULT,
) -> tuple[jax.Array, Metrics]:
  """:func:`bc_loss` over a batch: ``mean, log_std, target [B, L, A]``, ``mask [B, L]``."""
  checks.batch_dim(
    "bc_loss_batch",
    ("mean", "log_std", "target", "mask"),
    (mean, log_std, target, mask),
    (3, 3, 3, 2),
  )
  return checks.batch_mean(
    lambda m, s, t, k: bc_loss(m, s, t, k, kind=kind, beta=beta), mean, log_std, target, mask
  )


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
  checks.chunk_and_mask("tv_l1", chunk, mask)
  m = checks.fmask(mask, chunk)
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
  checks.chunk_and_mask("curvature", chunk, mask)
  m = checks.fmask(mask, chunk)
  d2 = chunk[2:] - 2.0 * chunk[1:-1] + chunk[:-2]
  return masked_sum(jnp.square(d2), m[2:] * m[1:-1] * m[:-2])


def continuity_loss(
  chunk: jax.Array, mask: jax.Array, lambda_tv: float = LAMBDA_TV, lambda_d2: float = LAMBDA_D2
) -> tuple[jax.Array, Metrics]:
  """``L_cont = λ_TV tv_l1(c) + λ_D2 curvature(c)`` of one raw chunk.

  Args:
    chunk: ``[L, A]``.
    mask: ``[L]``.
    lambda_tv, lambda_d2: weights (>= 0 when given as Python numbers).

  Returns:
    ``(loss, metrics)``: ``cont/loss``, ``cont/tv_l1``, ``cont/curvature`` (unweighted sums).
  """
  checks.check_real("continuity_loss", "lambda_tv", lambda_tv, low=0.0)
  checks.check_real("continuity_loss", "lambda_d2", lambda_d2, low=0.0)
  tv = tv_l1(chunk, mask)
  d2 = curvature(chunk, mask)
  loss = lambda_tv * tv + lambda_d2 * d2
  return loss, {"cont/loss": loss, "cont/tv_l1": tv, "cont/curvature": d2}


def continuity_loss_batch(
  chunk: jax.Array, mask: jax.Array, lambda_tv: float = LAMBDA_TV, lambda_d2: float = LAMBDA_D2
) -> tuple[jax.Array, Metrics]:
  """:func:`continuity_loss` over a batch: ``chunk [B, L, A]``, ``mask [B, L]``."""
  checks.batch_dim("continuity_loss_batch", ("chunk", "mask"), (chunk, mask), (3, 2))
  return checks.batch_mean(lambda c, m: continuity_loss(c, m, lambda_tv, lambda_d2), chunk, mask)


def seam_sq_error(
  prev_chunk: jax.Array,
  new_chunk: jax.Array,
  spec: ChunkSpec,
  mask: jax.Array | None = None,
  *,
  stop_gradient_prev: bool = True,
) -> jax.Array:
  """Unweighted seam term ``Σ_{j<O, valid} ||c_k[j] - sg(c_{k-1}[j+S])||²``.

  Args:
    prev_chunk: ``c_{k-1}`` ``[L, A]``.
    new_chunk: ``c_k`` ``[L, A]``.
    spec: chunk geometry.
    mask: ``[L]`` over the NEW chunk's positions (time ``t_k + j`` valid); only ``j < O`` is
      read. ``None`` means all valid. Pass 0s where there is no previous chunk.
    stop_gradient_prev: True (default, docs/design.md §2): the older chunk is a fixed target; False:
      both chunks take gradient.

  Returns:
    scalar (0 when O = 0).
  """
  checks.check_spec("seam_sq_error", spec)
  if mask is None:
    mask = jnp.ones((spec.L,), jnp.float32)
  checks.chunk_and_mask("seam_sq_error", new_chunk, mask, "new_chunk")
  if stop_gradient_prev:
    prev_chunk = jax.lax.stop_gradient(prev_chunk)
  delta = seam_discrepancy(prev_chunk, new_chunk, spec)
  return masked_sum(jnp.square(delta), checks.fmask(mask, new_chunk)[: spec.O])


def seam_loss(
  prev_chunk: jax.Array,
  new_chunk: jax.Array,
  spec: ChunkSpec,
  mask: jax.Array | None = None,
  *,
  lambda_b: float = LAMBDA_B,
  stop_gradient_prev: bool = True,
) -> tuple[jax.Array, Metrics]:
  """``L_bdry = λ_B Σ_{j<O} ||c_k[j] - sg(c_{k-1}[j+S])||²`` for one pair of raw chunks.

  Args: as :func:`seam_sq_error`, plus ``lambda_b`` (>= 0).

  Returns:
    ``(loss, metrics)``: ``seam/loss``, ``seam/sq_err`` (unweighted sum), ``seam/jump_l2``
    (mean of ``||δ[j]||_2`` over valid overlap positions: the Bjump of this pair).
  """
  checks.check_real("seam_loss", "lambda_b", lambda_b, low=0.0)
  sq = seam_sq_error(prev_chunk, new_chunk, spec, mask, stop_gradient_prev=stop_gradient_prev)
  if mask is None:
    mask = jnp.ones((spec.L,), jnp.float32)
  delta = seam_discrepancy(
    jax.lax.stop_gradient(prev_chunk), jax.lax.stop_gradient(new_chunk), spec
  )
  # The metric is stop-gradiented; the +tiny keeps sqrt's derivative at 0 finite regardless.
  jump = jnp.sqrt(jnp.sum(jnp.square(delta), axis=-1) + 1e-30)  # [O]
  loss = lambda_b * sq
  return loss, {
    "seam/loss": loss,
    "seam/sq_err": sq,
    "seam/jump_l2": masked_mean(jump, checks.fmask(mask, new_chunk)[: spec.O]),
  }


def seam_loss_batch(
  prev_chunk: jax.Array,
  new_chunk: jax.Array,
  spec: ChunkSpec,
  mask: jax.Array | None = None,
  *,
  lambda_b: float = LAMBDA_B,
  stop_gradient_prev: bool = True,
) -> tuple[jax.Array, Metrics]:
  """:func:`seam_loss` over a batch: chunks ``[B, L, A]``, ``mask [B, L]`` (or None)."""
  if mask is None:
    mask = jnp.ones(jnp.shape(new_chunk)[:2], jnp.float32)
  checks.batch_dim(
    "seam_loss_batch", ("prev_chunk", "new_chunk", "mask"), (prev_chunk, new_chunk, mask), (3, 3, 2)
  )
  return checks.batch_mean(
    lambda p, n, m: seam_loss(
      p, n, spec, m, lambda_b=lambda_b, stop_gradient_prev=stop_gradient_prev
    ),
    prev_chunk,
    new_chunk,
    mask,
  )


# ----------------------------------------------------------------------------------------------
# Supervised objective L_sup = L_BC + L_cont + L_bdry on a pair of consecutive windows.


@dataclasses.dataclass(frozen=True)
class SupervisedLossConfig:
  """Weights of ``L_sup`` (docs/design.md §2); frozen and hashable (a static jit argument).

  Its defaults are the paper's where it gives one and generic otherwise; the recommended
  recipe is built by :mod:`cfjax.config` (the table in docs/design.md §9).

  Attributes:
    bc_kind: ``"nll"``, ``"mse"`` or ``"beta_nll"`` (see :func:`bc_loss`).
    bc_beta: β of ``"beta_nll"``, in [0, 1].
    lambda_tv, lambda_d2, lambda_b: paper defaults 0.005, 0.005, 0.03.
    stop_gradient_prev: seam target ``sg(c_{k-1})`` (default) or gradient to both chunks.
    train_prev: the previous window is a demonstration window too: when True its BC and
      continuity terms are averaged with the new window's (so the loss keeps a one-window
      scale); when False only the new window gets BC and continuity terms.
  """

  bc_kind: str = "nll"
  bc_beta: float = BETA_NLL_DEFAULT
  lambda_tv: float = LAMBDA_TV
  lambda_d2: float = LAMBDA_D2
  lambda_b: float = LAMBDA_B
  stop_gradient_prev: bool = True
  train_prev: bool = True

  def __post_init__(self):
    if self.bc_kind not in BC_KINDS:
      raise ValueError(
        f"SupervisedLossConfig.bc_kind must be one of {BC_KINDS}, got {self.bc_kind!r}"
      )
    for name in ("lambda_tv", "lambda_d2", "lambda_b"):
      checks.check_real("SupervisedLossConfig", name, getattr(self, name), low=0.0)
    checks.check_real("SupervisedLossConfig", "bc_beta", self.bc_beta, low=0.0, high=1.0)
    for name in ("stop_gradient_prev", "train_prev"):
      if not isinstance(getattr(self, name), bool):
        raise ValueError(f"SupervisedLossConfig.{name} must be a bool, got {getattr(self, name)!r}")


def supervised_loss(
  mean_prev: jax.Array,
  log_std_prev: jax.Array,
  target_prev: jax.Array,
  mask_prev: jax.Array,
  mean: jax.Array,
  log_std: jax.Array,
  target: jax.Array,
  mask: jax.Array,
  spec: ChunkSpec,
  config: SupervisedLossConfig = SupervisedLossConfig(),
) -> tuple[jax.Array, Metrics]:
  """``L_sup`` of one pair of consecutive windows (start times ``t - S`` and ``t``).

  The raw predicted chunks are the Gaussian means (in the policy's normalised action units in
  the BC stage, docs/design.md §2). The seam term compares ``mean[j]`` with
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
  checks.check_spec("supervised_loss", spec)
  if not isinstance(config, SupervisedLossConfig):
    raise ValueError(f"supervised_loss: config must be a SupervisedLossConfig, got {config!r}")
  checks.chunk_and_mask("supervised_loss", mean, mask, "mean")
  checks.chunk_and_mask("supervised_loss", mean_prev, mask_prev, "mean_prev")
  checks.same_shape("supervised_loss", ("mean_prev", "mean"), (mean_prev, mean))
  bc_kw = dict(kind=config.bc_kind, beta=config.bc_beta)
  bc, metrics = bc_loss(mean, log_std, target, mask, **bc_kw)
  bc_prev = bc_loss(mean_prev, log_std_prev, target_prev, mask_prev, **bc_kw)[0]
  return structured_loss(bc, bc_prev, mean_prev, mask_prev, mean, mask, spec, config, metrics)


def structured_loss(
  bc: jax.Array,
  bc_prev: jax.Array,
  chunk_prev: jax.Array,
  mask_prev: jax.Array,
  chunk: jax.Array,
  mask: jax.Array,
  spec: ChunkSpec,
  config: SupervisedLossConfig,
  metrics: Metrics,
) -> tuple[jax.Array, Metrics]:
  """``L_sup`` from a head's likelihood terms ``bc`` (window k) and ``bc_prev`` (window k-1,
  averaged in with ``config.train_prev``) and its raw chunks ``chunk_prev, chunk [L, A]`` with
  masks ``[L]``: the continuity terms on each chunk and the seam term between them (the
  Gaussian head's means, :func:`supervised_loss`; the flow head's clean-chunk estimates).
  ``metrics`` (the likelihood's) gets ``cont/*``, ``seam/*`` and ``sup/*``."""
  metrics = dict(metrics)
  cont, cont_metrics = continuity_loss(chunk, mask, config.lambda_tv, config.lambda_d2)
  metrics.update(cont_metrics)
  if config.train_prev:
    cont_prev, _ = continuity_loss(chunk_prev, mask_prev, config.lambda_tv, config.lambda_d2)
    bc = 0.5 * (bc + bc_prev)
    cont = 0.5 * (cont + cont_prev)
  m_new = checks.fmask(mask, chunk)
  m_prev_shifted = jnp.concatenate(
    [checks.fmask(mask_prev, chunk)[spec.S :], jnp.zeros((spec.S,), m_new.dtype)]
  )
  seam, seam_metrics = seam_loss(
    chunk_prev,
    chunk,
    spec,
    m_new * m_prev_shifted,
    lambda_b=config.lambda_b,
    stop_gradient_prev=config.stop_gradient_prev,
  )
  metrics.update(seam_metrics)
  loss = bc + cont + seam
  metrics["sup/bc"] = bc
  metrics["sup/cont"] = cont
  metrics["sup/loss"] = loss
  return loss, metrics


def supervised_loss_batch(
  mean_prev: jax.Array,
  log_std_prev: jax.Array,
  target_prev: jax.Array,
  mask_prev: jax.Array,
  mean: jax.Array,
  log_std: jax.Array,
  target: jax.Array,
  mask: jax.Array,
  spec: ChunkSpec,
  config: SupervisedLossConfig = SupervisedLossConfig(),
) -> tuple[jax.Array, Metrics]:
  """:func:`supervised_loss` over a batch: chunks ``[B, L, A]``, masks ``[B, L]``."""
  arrays = (mean_prev, log_std_prev, target_prev, mask_prev, mean, log_std, target, mask)
  checks.batch_dim(
    "supervised_loss_batch",
    ("mean_prev", "log_std_prev", "target_prev", "mask_prev", "mean", "log_std", "target", "mask"),
    arrays,
    (3, 3, 3, 2, 3, 3, 3, 2),
  )
  return checks.batch_mean(lambda *a: supervised_loss(*a, spec, config), *arrays)


def _entry_name(entry) -> str | None:
  for attr in ("key", "name"):
    if hasattr(entry, attr):
      return str(getattr(entry, attr))
  return None


def _leaf_name(path) -> str | None:
  return _entry_name(path[-1]) if path else None


def l1_prior(
  params: Any, coef: float = LAMBDA_PRIOR, *, kernels_only: bool = True
) -> tuple[jax.Array, Metrics]:
  """The "sparsity prior" ``λ Σ|θ|`` (our reading of the paper: an L1 penalty on parameters).

  Args:
    params: a pytree of arrays (e.g. flax ``params``).
    coef: λ >= 0 (paper default 2e-4).
    kernels_only: True (default): only leaves named in :data:`WEIGHT_LEAF_NAMES`
      (``kernel``) outside :data:`PRIOR_EXCLUDED_MODULES` (the log-std head) count; biases,
      embeddings, norm scales and free log-std parameters are left out. False: every leaf
      counts.

  Returns:
    ``(loss, metrics)``: ``prior/loss``, ``prior/l1_norm`` (unweighted), ``prior/num_params``
    (number of penalised entries). A pytree without matching leaves gives 0.
  """
  checks.check_real("l1_prior", "coef", coef, low=0.0)
  leaves = jax.tree_util.tree_flatten_with_path(params)[0]
  if kernels_only:
    leaves = [
      (p, x)
      for p, x in leaves
      if _leaf_name(p) in WEIGHT_LEAF_NAMES
      and not any(_entry_name(e) in PRIOR_EXCLUDED_MODULES for e in p[:-1])
    ]
  norm = sum((jnp.sum(jnp.abs(x)) for _, x in leaves), jnp.zeros((), jnp.float32))
  count = sum(int(jnp.size(x)) for _, x in leaves)
  loss = coef * norm
  return loss, {
    "prior/loss": loss,
    "prior/l1_norm": norm,
    "prior/num_params": jnp.asarray(count, jnp.float32),
  }
