"""Flow matching over normalised action chunks, and the inference-time methods built on it:
real-time chunking's guided inpainting (Black et al., 2025) and bidirectional decoding's
sample selection (Liu et al., 2024). Pure functions; docs/design.md §10.

Conventions (those of π0 and the RTC paper): flow time ``t ∈ [0, 1]`` runs from noise (``t =
0``) to the chunk (``t = 1``) along the straight path ``x_t = (1 - t)·ε + t·c``, whose velocity
is ``c - ε``. A velocity model ``v(x_t, t)`` is trained to regress it (:func:`flow_matching_loss`);
its clean-chunk estimate at any ``t`` is ``ĉ = x_t + (1 - t)·v`` (:func:`clean_estimate`), and
a chunk is drawn by integrating ``dx/dt = v`` from ``x_0 = ε`` with K Euler steps
(:func:`euler_sample`). Times may be per chunk position (``[B, L]``): training-time RTC gives the
d frozen positions ``t = 1`` (:func:`prefix_times`).

Shapes: ``B`` chunks, ``L`` positions, ``A`` action dimensions; every function takes the chunk
axis ``[B, L, A]`` unless it says otherwise.
"""

from __future__ import annotations

from typing import Callable

from cfjax import _platform  # noqa: F401  (XLA flags before jax)

import jax
import jax.numpy as jnp

PREFIX_SCHEDULES = ("linear", "exp")
MIN_REMAINING_TIME = 1e-3  # floor of 1 - t in velocity_of_clean
TIME_DISTS = ("uniform", "beta")  # training flow times: sample_times
BETA_TIME = (1.5, 0.999)  # π0's: t = s (1 - u), u ~ Beta(1.5, 1), s = 0.999

# velocity_fn(x [B, L, A], t [B] or [B, L]) -> v [B, L, A]
VelocityFn = Callable[[jax.Array, jax.Array], jax.Array]


def _time_axes(t: jax.Array) -> jax.Array:
  """``t [B]`` or ``[B, L]`` broadcast against ``[B, L, A]``."""
  t = jnp.asarray(t)
  return t[:, None, None] if t.ndim == 1 else t[..., None]


def interpolate(noise: jax.Array, chunk: jax.Array, t: jax.Array) -> jax.Array:
  """``x_t = (1 - t)·noise + t·chunk``; ``noise, chunk [B, L, A]``, ``t [B]`` or ``[B, L]``."""
  tt = _time_axes(t)
  return (1.0 - tt) * noise + tt * chunk


def sample_times(
  key: jax.Array, num: int, dist: str, dtype=jnp.float32, zero_share: float = 0.0
) -> jax.Array:
  """Flow times ``t [num]`` of training pairs: ``"uniform"`` on ``[0, 1)``, or ``"beta"``, π0's
  (Black et al., 2024), which weights the noisy end: ``t = s (1 - u)`` with ``u ~ Beta(a, 1)``,
  ``(a, s) =`` :data:`BETA_TIME`, so ``p(t) = (a / s) (1 - t / s)^(a - 1)`` on ``[0, s]`` and
  ``E[t] = s / (a + 1)`` (0.4). With ``zero_share`` q > 0 each time is instead 0 with
  probability q (the pure-noise end, where the clean estimate is the conditional mean a
  ``flow_deterministic="mean"`` head executes; the draw from ``fold_in(key, 1)``, so q = 0
  gives the plain distribution's times). Unknown ``dist`` or q outside [0, 1): ValueError."""
  if not 0.0 <= zero_share < 1.0:
    raise ValueError(f"zero_share must be in [0, 1), got {zero_share!r}")
  if dist == "uniform":
    t = jax.random.uniform(key, (num,), dtype)
  elif dist == "beta":
    a, s = BETA_TIME
    t = s * (1.0 - jax.random.beta(key, a, 1.0, (num,), dtype))
  else:
    raise ValueError(f"flow time distribution must be one of {TIME_DISTS}, got {dist!r}")
  if zero_share == 0.0:
    return t
  at_zero = jax.random.uniform(jax.random.fold_in(key, 1), (num,)) < zero_share
  return jnp.where(at_zero, jnp.zeros_like(t), t)


def velocity_target(noise: jax.Array, chunk: jax.Array) -> jax.Array:
  """The straight path's velocity ``chunk - noise`` ``[B, L, A]``."""
  return chunk - noise


def flow_matching_loss(
  velocity: jax.Array, noise: jax.Array, chunk: jax.Array, mask: jax.Array | None = None
) -> jax.Array:
  """Mean over the valid entries of ``(v - (chunk - noise))²``.

  Args:
    velocity, noise, chunk: ``[B, L, A]``.
    mask: ``[B, L]`` valid positions (1) or None (all).

  Returns:
    A scalar: the squared error summed over valid positions and dimensions, divided by their
    count (positions × ``A``), so a batch with padding has the scale of one without.
  """
  err = jnp.square(velocity - velocity_target(noise, chunk))
  if mask is None:
    return jnp.mean(err)
  m = jnp.asarray(mask, err.dtype)[..., None]
  return jnp.sum(err * m) / jnp.maximum(jnp.sum(m) * err.shape[-1], 1.0)


def clean_estimate(x_t: jax.Array, velocity: jax.Array, t: jax.Array) -> jax.Array:
  """The chunk the velocity points to: ``ĉ = x_t + (1 - t)·v`` ``[B, L, A]`` (exact at ``t =
  1``; what the seam and continuity terms and RTC's guidance read)."""
  return x_t + (1.0 - _time_axes(t)) * velocity


def velocity_of_clean(x_t: jax.Array, clean: jax.Array, t: jax.Array) -> jax.Array:
  """The velocity whose clean estimate is ``clean``: ``(ĉ - x_t) / (1 - t)`` ``[B, L, A]`` (the
  inverse of :func:`clean_estimate`; a clean-chunk head's velocity). ``1 - t`` is floored at
  :data:`MIN_REMAINING_TIME`, so positions given clean (``t = 1``, training-time RTC) get a
  finite velocity toward ``ĉ``; an Euler step from ``t = 1 - dt`` lands on ``ĉ``."""
  remaining = jnp.maximum(1.0 - _time_axes(t), MIN_REMAINING_TIME)
  return (clean - x_t) / remaining


def euler_sample(velocity_fn: VelocityFn, noise: jax.Array, num_steps: int) -> jax.Array:
  """Integrates ``dx/dt = velocity_fn(x, t)`` from ``x_0 = noise`` ``[B, L, A]`` to ``t = 1``
  with ``num_steps`` Euler steps at ``t_k = k / num_steps`` (``lax.scan``); returns ``x_1``."""
  if isinstance(num_steps, bool) or not isinstance(num_steps, int) or num_steps < 1:
    raise ValueError(f"num_steps must be an int >= 1, got {num_steps!r}")
  dt = 1.0 / num_steps
  batch = noise.shape[0]

  def step(x, k):
    t = jnp.full((batch,), k * dt, noise.dtype)
    return x + dt * velocity_fn(x, t), None

  x1, _ = jax.lax.scan(step, noise, jnp.arange(num_steps))
  return x1


def prefix_times(t: jax.Array, L: int, d: jax.Array | int) -> jax.Array:
  """Training-time RTC's per-position flow times ``[B, L]``: ``t [B]`` on positions ``j >=
  d``, 1 (clean, given) on the ``d`` frozen ones; ``d`` an int or ``[B]``."""
  d = jnp.broadcast_to(jnp.asarray(d), t.shape)
  frozen = jnp.arange(L)[None, :] < d[:, None]
  return jnp.where(frozen, 1.0, t[:, None])


def prefix_sample(
  velocity_fn: VelocityFn, noise: jax.Array, prefix: jax.Array, d, num_steps: int
) -> jax.Array:
  """Training-time RTC's draw: :func:`euler_sample` with the first ``d`` positions given clean.

  Positions ``j < d`` hold ``prefix`` throughout, at flow time 1 (:func:`prefix_times`), the
  rest start from ``noise`` and integrate; ``velocity_fn`` takes per-position times ``[B, L]``.

  Args:
    noise, prefix: ``[B, L, A]`` (``prefix`` anything beyond position ``d``).
    d: the frozen positions, an int or ``[B]``.
    num_steps: K Euler steps.
  """
  L = noise.shape[1]
  batch = noise.shape[0]
  d = jnp.broadcast_to(jnp.asarray(d), (batch,))
  frozen = (jnp.arange(L)[None, :] < d[:, None])[..., None]

  def field(x, t):
    x = jnp.where(frozen, prefix, x)
    return jnp.where(frozen, 0.0, velocity_fn(x, prefix_times(t, L, d)))

  x1 = euler_sample(field, jnp.where(frozen, prefix, noise), num_steps)
  return jnp.where(frozen, prefix, x1)


def prefix_weights(L: int, d: int, O: int, schedule: str = "exp") -> jax.Array:
  """RTC's soft mask ``W [L]`` over a new chunk's positions: 1 on the ``d`` frozen ones, decaying
  over the rest of the overlap ``d <= j < O`` with ``c_j = (O - j) / (O - d + 1)`` (``"linear"``:
  ``c_j``; ``"exp"``: ``c_j (e^{c_j} - 1) / (e - 1)``), 0 on the future ``j >= O``.

  ``O`` is the positions the previous plan still covers (the overlap, ``L - S``), ``d`` the
  inference delay in control steps (``0 <= d <= O``)."""
  if schedule not in PREFIX_SCHEDULES:
    raise ValueError(f"schedule must be one of {PREFIX_SCHEDULES}, got {schedule!r}")
  if not 0 <= d <= O <= L:
    raise ValueError(f"prefix_weights needs 0 <= d <= O <= L, got d={d}, O={O}, L={L}")
  j = jnp.arange(L, dtype=jnp.float32)
  c = (O - j) / (O - d + 1)
  if schedule == "exp":
    c = c * jnp.expm1(c) / (jnp.e - 1.0)
  return jnp.where(j < d, 1.0, jnp.where(j < O, c, 0.0))


def guidance_weight(t: jax.Array, max_weight: float) -> jax.Array:
  """RTC's guidance weight ``min(β, (1 - t)/t · 1/r_t²)`` with ``r_t² = (1 - t)² / (t² + (1 -
  t)²)``, i.e. ``(t² + (1 - t)²) / (t (1 - t))``: 2 at ``t = 1/2`` (its minimum), growing as
  ``1/t`` near the noise and ``1/(1 - t)`` near the chunk; ``β = max_weight`` clips it (and is
  its value at ``t = 0`` and ``t = 1``)."""
  t = jnp.asarray(t)
  inside = (t > 0.0) & (t < 1.0)
  safe = jnp.where(inside, t, 0.5)
  w = (safe**2 + (1.0 - safe) ** 2) / (safe * (1.0 - safe))
  return jnp.where(inside, jnp.minimum(w, max_weight), max_weight)


def guided_velocity(
  velocity_fn: VelocityFn,
  x_t: jax.Array,
  t: jax.Array,
  target: jax.Array,
  weights: jax.Array,
  max_weight: float,
) -> jax.Array:
  """RTC's inpainting velocity (ΠGDM guidance): ``v + g(t) · J^T (W ⊙ (target - ĉ))`` with ``ĉ =
  x_t + (1 - t) v(x_t, t)`` and ``J = ∂ĉ/∂x_t`` (one ``jax.vjp`` through the model), so the
  sample's clean estimate is pulled toward ``target`` where ``W`` is large.

  Args:
    velocity_fn: the model's ``v(x [B, L, A], t [B]) -> [B, L, A]``.
    x_t: ``[B, L, A]``; t: ``[B]``.
    target: ``[B, L, A]`` the previous plan on the new chunk's positions (anything where ``W``
      is 0).
    weights: ``[L]`` or ``[B, L]`` (:func:`prefix_weights`).
    max_weight: ``β``, the clip of :func:`guidance_weight`.
  """

  def denoise(x):
    v = velocity_fn(x, t)
    return clean_estimate(x, v, t), v

  estimate, vjp, v = jax.vjp(denoise, x_t, has_aux=True)
  w = jnp.broadcast_to(weights, x_t.shape[:2])[..., None]
  (correction,) = vjp(w * (target - estimate))
  return v + _time_axes(guidance_weight(t, max_weight)) * correction


def rtc_sample(
  velocity_fn: VelocityFn,
  noise: jax.Array,
  target: jax.Array,
  weights: jax.Array,
  num_steps: int,
  max_weight: float,
) -> jax.Array:
  """:func:`euler_sample` of :func:`guided_velocity`: a chunk ``[B, L, A]`` inpainted toward
  ``target`` under the soft mask ``weights``."""
  return euler_sample(
    lambda x, t: guided_velocity(velocity_fn, x, t, target, weights, max_weight),
    noise,
    num_steps,
  )


def backward_coherence(samples: jax.Array, previous: jax.Array, weights: jax.Array) -> jax.Array:
  """BID's backward criterion ``Σ_j W_j ||s_j - prev_j||₂`` per sample: ``samples [N, B, L, A]``,
  ``previous [B, L, A]``, ``weights [L]`` or ``[B, L]`` -> ``[N, B]`` (lower = more coherent)."""
  err = jnp.linalg.norm(samples - previous[None], axis=-1)  # [N, B, L]
  return jnp.sum(err * weights, axis=-1)


def forward_contrast(samples: jax.Array, positive: jax.Array, negative: jax.Array) -> jax.Array:
  """BID's forward criterion per sample ``[N, B]``: the mean over the ``K`` positive references
  of ``Σ_j ||s_j - p_j||`` minus the same over the ``K`` negative ones (lower = closer to the
  strong policy's likely modes than to the weak one's). ``samples [N, B, L, A]``, ``positive,
  negative [K, B, L, A]``."""

  def mean_distance(refs):
    d = jnp.linalg.norm(samples[:, None] - refs[None], axis=-1)  # [N, K, B, L]
    return jnp.mean(jnp.sum(d, axis=-1), axis=1)

  return mean_distance(positive) - mean_distance(negative)


def bid_select(
  samples: jax.Array,
  previous: jax.Array,
  weights: jax.Array,
  weak_samples: jax.Array | None = None,
  num_references: int = 0,
) -> tuple[jax.Array, jax.Array]:
  """Bidirectional decoding: the sample minimising backward coherence plus (with
  ``weak_samples``) forward contrast, whose references are the ``num_references`` most coherent
  strong samples (positive) and weak ones (negative).

  Args:
    samples: ``[N, B, L, A]`` the policy's N sampled chunks per decision.
    previous: ``[B, L, A]`` the previous plan on the new chunk's positions.
    weights: ``[L]`` or ``[B, L]`` where coherence counts (:func:`prefix_weights`).
    weak_samples: ``[N, B, L, A]`` a weaker policy's samples, or None (backward only).
    num_references: ``K`` (``1 <= K <= N``) with ``weak_samples``.

  Returns:
    ``(chunk [B, L, A], index [B])``.
  """
  score = backward_coherence(samples, previous, weights)  # [N, B]
  if weak_samples is not None:
    n = samples.shape[0]
    if not 1 <= num_references <= n:
      raise ValueError(f"num_references must be in [1, {n}], got {num_references!r}")

    def best(chunks, coherence):
      idx = jax.lax.top_k(-coherence.T, num_references)[1].T  # [K, B]
      return jnp.take_along_axis(chunks, idx[:, :, None, None], axis=0)

    weak_score = backward_coherence(weak_samples, previous, weights)
    score = score + forward_contrast(samples, best(samples, score), best(weak_samples, weak_score))
  index = jnp.argmin(score, axis=0)  # [B]
  chunk = jnp.take_along_axis(samples, index[None, :, None, None], axis=0)[0]
  return chunk, index
