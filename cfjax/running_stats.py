"""Running observation statistics, a separate pure piece in the style of Brax's running
statistics (Welford's parallel form): :class:`RunningStats`, :func:`init_running_stats`,
:func:`update_running_stats`, :func:`normalize`. The networks take whatever observation they
are given; the fixed normalisers a network config stores are :mod:`cfjax.normalization`.
"""

from __future__ import annotations

from cfjax import _platform  # noqa: F401  (XLA flags before jax)

import chex
from flax import struct
import jax
import jax.numpy as jnp

from cfjax.networks import check_size


@struct.dataclass
class RunningStats:
  """Running mean / variance (Welford, parallel form). ``mean, var [obs]``, ``count []``."""

  mean: jax.Array
  summed_var: jax.Array
  count: jax.Array

  @property
  def std(self) -> jax.Array:
    return jnp.sqrt(self.summed_var / jnp.maximum(self.count, 1.0))


def init_running_stats(obs_size: int) -> RunningStats:
  check_size("obs_size", obs_size)
  return RunningStats(
    mean=jnp.zeros((obs_size,)), summed_var=jnp.zeros((obs_size,)), count=jnp.zeros(())
  )


def update_running_stats(
  stats: RunningStats, obs: jax.Array, mask: jax.Array | None = None
) -> RunningStats:
  """Adds a batch of observations ``[N, obs]`` (optional ``mask [N]``) to the statistics."""
  chex.assert_rank(obs, 2)
  chex.assert_shape(obs, (None,) + stats.mean.shape)
  w = jnp.ones(obs.shape[:1]) if mask is None else mask.astype(obs.dtype)
  chex.assert_shape(w, obs.shape[:1])
  n = w.sum()
  batch_mean = (w[:, None] * obs).sum(0) / jnp.maximum(n, 1.0)
  batch_m2 = (w[:, None] * (obs - batch_mean) ** 2).sum(0)
  total = stats.count + n
  delta = batch_mean - stats.mean
  mean = stats.mean + delta * n / jnp.maximum(total, 1.0)
  m2 = stats.summed_var + batch_m2 + delta**2 * stats.count * n / jnp.maximum(total, 1.0)
  return RunningStats(mean=mean, summed_var=m2, count=total)


def normalize(
  stats: RunningStats, obs: jax.Array, std_min: float = 1e-6, max_abs: float = 10.0
) -> jax.Array:
  """``clip((obs - mean) / max(std, std_min), ±max_abs)``; identity at count 0.

  ``obs [..., obs]``.
  """
  chex.assert_shape(obs, (..., stats.mean.shape[-1]))
  std = jnp.where(stats.count > 0, jnp.maximum(stats.std, std_min), 1.0)
  return jnp.clip((obs - stats.mean) / std, -max_abs, max_abs)
