"""AWAC's losses (docs/design.md §3; paper Eqs. loss_qv, adv_weight, L_AWAC, loss_total): the
advantage weights, the actor's weighted likelihood, the expectile value and TD losses, and
the whole policy loss with the continuity and seam terms of :mod:`cfjax.losses`.

The conventions are :mod:`cfjax.losses`' (per-example functions, ``*_batch`` wrappers, masked
sums per chunk, masked means over transitions, flat ``"group/name"`` metrics).
"""

from __future__ import annotations

import dataclasses
import math

from cfjax import _platform  # noqa: F401  (sets XLA_FLAGS before jax is imported)

import chex
import jax
import jax.numpy as jnp

from cfjax import loss_checks as checks
from cfjax.chunking import ChunkSpec
from cfjax.loss_checks import Metrics, masked_mean, masked_sum
from cfjax.losses import (
  LAMBDA_B,
  LAMBDA_D2,
  LAMBDA_TV,
  continuity_loss,
  gaussian_entropy,
  gaussian_kl,
  gaussian_log_prob,
  seam_loss,
)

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
  checks.check_real("advantage_weights", "temperature", temperature, low=0.0, low_open=True)
  checks.check_real("advantage_weights", "w_max", w_max, low=1.0)
  advantage = jax.lax.stop_gradient(advantage)
  log_w = jnp.minimum(jnp.maximum(advantage, 0.0) / temperature, jnp.log(w_max))
  return jax.lax.stop_gradient(jnp.clip(jnp.exp(log_w), 1.0, w_max))


def awac_actor_loss(
  mean: jax.Array, log_std: jax.Array, actions: jax.Array, weights: jax.Array, mask: jax.Array
) -> tuple[jax.Array, Metrics]:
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
  checks.chunk_and_mask("awac_actor_loss", mean, mask, "mean")
  checks.same_shape("awac_actor_loss", ("mean", "log_std", "actions"), (mean, log_std, actions))
  checks.expect(
    "awac_actor_loss",
    f"weights must be [L] = [{jnp.shape(mean)[0]}], got shape {jnp.shape(weights)}",
    chex.assert_shape,
    weights,
    (jnp.shape(mean)[0],),
  )
  weights = jax.lax.stop_gradient(weights)
  log_prob = gaussian_log_prob(mean, log_std, actions)
  loss = -masked_sum(weights * log_prob, mask)
  return loss, {
    "awac/actor_loss": loss,
    "awac/log_prob": masked_mean(log_prob, mask),
    "awac/weight_mean": masked_mean(weights, mask),
  }


def awac_actor_loss_batch(
  mean: jax.Array, log_std: jax.Array, actions: jax.Array, weights: jax.Array, mask: jax.Array
) -> tuple[jax.Array, Metrics]:
  """:func:`awac_actor_loss` over a batch: ``[B, L, A]`` arrays, ``weights, mask [B, L]``."""
  checks.batch_dim(
    "awac_actor_loss_batch",
    ("mean", "log_std", "actions", "weights", "mask"),
    (mean, log_std, actions, weights, mask),
    (3, 3, 3, 2, 2),
  )
  return checks.batch_mean(awac_actor_loss, mean, log_std, actions, weights, mask)


def expectile_weight(u: jax.Array, expectile: float) -> jax.Array:
  """``ρ_τe(u) = |τ_e - 1{u < 0}|`` elementwise."""
  checks.check_real("expectile_weight", "expectile", expectile, low=0.0, high=1.0)
  return jnp.abs(expectile - (u < 0).astype(jnp.result_type(u, jnp.float32)))


def _critic_mask(fn_name: str, mask, ref: jax.Array) -> jax.Array:
  if mask is None:
    return jnp.ones(jnp.shape(ref), jnp.float32)
  checks.expect(
    fn_name,
    f"mask must be [B] = {tuple(jnp.shape(ref))}, got shape {jnp.shape(mask)}",
    chex.assert_shape,
    mask,
    jnp.shape(ref),
  )
  return mask


def _heads(fn_name: str, q: jax.Array, ref_name: str, ref: jax.Array) -> jax.Array:
  """Returns ``q`` as ``[H, B]``; ``q`` is ``[B]`` (one head) or ``[H, B]`` (H heads)."""
  checks.expect(
    fn_name, f"{ref_name} must be [B], got shape {jnp.shape(ref)}", chex.assert_rank, ref, 1
  )
  checks.expect(
    fn_name, f"q must be [B] or [H, B], got shape {jnp.shape(q)}", chex.assert_rank, q, {1, 2}
  )
  q2 = q[None] if jnp.ndim(q) == 1 else q
  if jnp.shape(q2)[1] != jnp.shape(ref)[0]:
    raise checks.ShapeError(
      f"{fn_name}: q has batch size {jnp.shape(q2)[1]} (shape {jnp.shape(q)}), "
      f"{ref_name} has {jnp.shape(ref)[0]}"
    )
  return q2


def value_loss(
  q: jax.Array, v: jax.Array, *, expectile: float = 0.7, mask: jax.Array | None = None
) -> tuple[jax.Array, Metrics]:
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
  return loss, {
    "value/loss": loss,
    "value/v_mean": masked_mean(v, mask),
    "value/adv_mean": masked_mean(adv, mask),
  }


def td_target(
  reward: jax.Array, done: jax.Array, next_v: jax.Array, *, discount: float
) -> jax.Array:
  """``sg(r + γ (1 - done) V(s'))``; ``done`` is 1 only where s' is terminal (no bootstrap).

  A time-limit truncation is not terminal: pass done = 0 there. Shapes ``[B]``.
  """
  checks.check_real("td_target", "discount", discount, low=0.0, high=1.0)
  checks.same_shape("td_target", ("reward", "done", "next_v"), (reward, done, next_v))
  done = jnp.asarray(done).astype(jnp.result_type(reward, jnp.float32))
  return jax.lax.stop_gradient(reward + discount * (1.0 - done) * next_v)


def q_loss(
  q: jax.Array,
  reward: jax.Array,
  done: jax.Array,
  next_v: jax.Array,
  *,
  discount: float = 0.99,
  mask: jax.Array | None = None,
) -> tuple[jax.Array, Metrics]:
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
  return loss, {
    "critic/q_loss": loss,
    "critic/q_mean": masked_mean(jnp.mean(q_heads, 0), mask),
    "critic/target_mean": masked_mean(target, mask),
  }


# ----------------------------------------------------------------------------------------------
# The AWAC policy objective L_total (paper Eq. loss_total) and the L1 parameter prior.


@dataclasses.dataclass(frozen=True)
class AWACLossConfig:
  """Coefficients of the AWAC stage (docs/design.md §3); frozen and hashable.

  Its defaults are the paper's where it gives one and generic otherwise; the recommended
  recipe is built by :mod:`cfjax.config` (the table in docs/design.md §9).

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
    checks.check_real("AWACLossConfig", "temperature", self.temperature, low=0.0, low_open=True)
    checks.check_real("AWACLossConfig", "w_max", self.w_max, low=1.0)
    for name in ("lambda_tv", "lambda_d2", "lambda_b", "beta_kl", "lambda_h"):
      checks.check_real("AWACLossConfig", name, getattr(self, name), low=0.0)
    checks.check_real("AWACLossConfig", "expectile", self.expectile, low=0.0, high=1.0)
    checks.check_real("AWACLossConfig", "discount", self.discount, low=0.0, high=1.0)
    if not isinstance(self.stop_gradient_prev, bool):
      raise ValueError(
        f"AWACLossConfig.stop_gradient_prev must be a bool, got {self.stop_gradient_prev!r}"
      )


def awac_policy_loss(
  mean: jax.Array,
  log_std: jax.Array,
  actions: jax.Array,
  advantages: jax.Array,
  exec_mask: jax.Array,
  chunk_mask: jax.Array,
  prev_chunk: jax.Array,
  seam_mask: jax.Array,
  mean_old: jax.Array,
  log_std_old: jax.Array,
  spec: ChunkSpec,
  config: AWACLossConfig = AWACLossConfig(),
) -> tuple[jax.Array, Metrics]:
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
  checks.check_spec("awac_policy_loss", spec)
  if not isinstance(config, AWACLossConfig):
    raise ValueError(f"awac_policy_loss: config must be an AWACLossConfig, got {config!r}")
  checks.chunk_and_mask("awac_policy_loss", mean, chunk_mask, "mean")
  checks.expect(
    "awac_policy_loss",
    f"advantages must be [L] = [{jnp.shape(mean)[0]}], got shape {jnp.shape(advantages)}",
    chex.assert_shape,
    advantages,
    (jnp.shape(mean)[0],),
  )
  weights = advantage_weights(advantages, temperature=config.temperature, w_max=config.w_max)
  actor, metrics = awac_actor_loss(mean, log_std, actions, weights, exec_mask)
  cont, cont_metrics = continuity_loss(mean, chunk_mask, config.lambda_tv, config.lambda_d2)
  seam, seam_metrics = seam_loss(
    prev_chunk,
    mean,
    spec,
    seam_mask,
    lambda_b=config.lambda_b,
    stop_gradient_prev=config.stop_gradient_prev,
  )
  kl = gaussian_kl(mean, log_std, mean_old, log_std_old, chunk_mask)
  entropy = gaussian_entropy(log_std, chunk_mask)
  loss = actor + cont + seam + config.beta_kl * kl - config.lambda_h * entropy
  clipped = (
    jnp.maximum(jax.lax.stop_gradient(advantages), 0.0) / config.temperature
    >= math.log(config.w_max)
  ).astype(jnp.float32)
  metrics.update(cont_metrics)
  metrics.update(seam_metrics)
  metrics.update(
    {
      "awac/loss": loss,
      "awac/kl": kl,
      "awac/entropy": entropy,
      "awac/weight_clip_frac": masked_mean(clipped, exec_mask),
    }
  )
  return loss, metrics


def awac_policy_loss_batch(
  mean: jax.Array,
  log_std: jax.Array,
  actions: jax.Array,
  advantages: jax.Array,
  exec_mask: jax.Array,
  chunk_mask: jax.Array,
  prev_chunk: jax.Array,
  seam_mask: jax.Array,
  mean_old: jax.Array,
  log_std_old: jax.Array,
  spec: ChunkSpec,
  config: AWACLossConfig = AWACLossConfig(),
) -> tuple[jax.Array, Metrics]:
  """:func:`awac_policy_loss` over a batch: ``[B, L, A]`` chunks, ``[B, L]`` masks/advantages."""
  arrays = (
    mean,
    log_std,
    actions,
    advantages,
    exec_mask,
    chunk_mask,
    prev_chunk,
    seam_mask,
    mean_old,
    log_std_old,
  )
  checks.batch_dim(
    "awac_policy_loss_batch",
    (
      "mean",
      "log_std",
      "actions",
      "advantages",
      "exec_mask",
      "chunk_mask",
      "prev_chunk",
      "seam_mask",
      "mean_old",
      "log_std_old",
    ),
    arrays,
    (3, 3, 3, 2, 2, 2, 3, 2, 3, 3),
  )
  return checks.batch_mean(lambda *a: awac_policy_loss(*a, spec, config), *arrays)
