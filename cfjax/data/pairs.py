"""Chunk-pair sampling for the supervised objective (docs/design.md §2).

:func:`sample_chunk_pairs` cuts pairs of consecutive chunk windows (starts ``t - S`` and ``t``)
of one episode of a :class:`cfjax.data.DemoSet`, uniformly over all valid pairs;
:func:`make_chunk_pair_sampler` validates the demos once and returns a jitted sampler.
"""

from __future__ import annotations

from cfjax import _platform  # noqa: F401  (sets XLA_FLAGS before jax is imported)

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from cfjax.chunking import ChunkSpec
from cfjax.data.demos import DemoSet, check_demos

__all__ = [
  "ChunkPairBatch",
  "slice_chunk_pair",
  "num_chunk_pairs",
  "sample_chunk_pairs",
  "make_chunk_pair_sampler",
]


@struct.dataclass
class ChunkPairBatch:
  """Consecutive chunk windows (k-1, k) starting at ``t - S`` and ``t`` of one episode.

  Axis 1 indexes the window: 0 is the older window (start ``t - S``), 1 the newer (start ``t``).

  Attributes:
    obs: ``[B, 2, obs]`` observation at each window start.
    history: ``[B, 2, p, A]`` the p actions before each window start, oldest first
      (``a_{s-p}, ..., a_{s-1}``), zero before the episode start.
    history_mask: ``[B, 2, p]`` float32, 1 where the history entry exists (time >= 0).
    target: ``[B, 2, L, A]`` expert actions ``a_s, ..., a_{s+L-1}``, zero past the episode end.
    target_mask: ``[B, 2, L]`` float32, 1 where the target step is inside the episode.
    instruction: ``[B, 2, W] int32`` the instruction in force at each window start.
    episode: ``[B] int32`` episode index (-1 where no valid pair exists; traced use only).
    t: ``[B] int32`` start of the newer window (-1 likewise).
  """

  obs: jax.Array
  history: jax.Array
  history_mask: jax.Array
  target: jax.Array
  target_mask: jax.Array
  instruction: jax.Array
  episode: jax.Array
  t: jax.Array


def _check_spec(spec, p, batch_size=None):
  if not isinstance(spec, ChunkSpec):
    raise ValueError(f"spec must be a cfjax.chunking.ChunkSpec, got {spec!r}")
  if isinstance(p, bool) or not isinstance(p, (int, np.integer)) or p < 0:
    raise ValueError(f"p (history length) must be an int >= 0, got {p!r}")
  if batch_size is not None and (
    isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 1
  ):
    raise ValueError(f"batch_size must be an int >= 1, got {batch_size!r}")


def _window(obs, actions, length, start, chunk_len: int, p: int):
  """One window of one episode: obs [obs], history [p, A] + mask, target [L, A] + mask."""
  num_steps = actions.shape[0]
  hist_t = start - p + jnp.arange(p)
  hist_valid = hist_t >= 0
  history = actions[jnp.clip(hist_t, 0, num_steps - 1)] * hist_valid[:, None]
  tgt_t = start + jnp.arange(chunk_len)
  tgt_valid = tgt_t < length
  target = actions[jnp.clip(tgt_t, 0, num_steps - 1)] * tgt_valid[:, None]
  return (
    obs[start],
    history,
    hist_valid.astype(jnp.float32),
    target,
    tgt_valid.astype(jnp.float32),
  )


def slice_chunk_pair(demos: DemoSet, episode, t, spec: ChunkSpec, p: int) -> ChunkPairBatch:
  """The window pair (starts ``t - S`` and ``t``) of one episode; vmap it over (episode, t).

  Args:
    demos: the demonstrations (jax arrays), ``obs [N, T, obs]``, ``actions [N, T, A]``.
    episode: ``[] int32`` episode index.
    t: ``[] int32`` start of the newer window, ``S <= t < length[episode]``.
    spec: chunk geometry (static).
    p: history length (static).

  Returns:
    A ChunkPairBatch without the batch axis: ``obs [2, obs]``, ``history [2, p, A]``,
    ``history_mask [2, p]``, ``target [2, L, A]``, ``target_mask [2, L]``,
    ``instruction [2, W]``, ``episode []``, ``t []``.
  """
  chex.assert_rank([episode, t], 0)
  obs_e, act_e, len_e = demos.obs[episode], demos.actions[episode], demos.length[episode]
  starts = jnp.stack([t - spec.S, t])
  o, h, hm, g, gm = jax.vmap(_window, (None, None, None, 0, None, None))(
    obs_e, act_e, len_e, starts, spec.L, p
  )
  return ChunkPairBatch(
    obs=o,
    history=h,
    history_mask=hm,
    target=g,
    target_mask=gm,
    instruction=demos.instruction[episode][jnp.clip(starts, 0, demos.instruction.shape[1] - 1)],
    episode=episode,
    t=t,
  )


def _check_has_pairs(length, spec: ChunkSpec) -> None:
  lengths = np.asarray(length)
  if not np.any(lengths > spec.S):
    raise ValueError(
      f"no episode can give a chunk pair: every length <= S={spec.S} (lengths "
      f"{lengths.tolist()[:10]}{'...' if lengths.size > 10 else ''}, N={lengths.size}); "
      "a pair needs length > S"
    )


def num_chunk_pairs(length, spec: ChunkSpec):
  """Valid pair start times per episode, ``max(length - S, 0)`` (``[N]``, same array type)."""
  return (length - spec.S).clip(min=0)


def sample_chunk_pairs(
  key, demos: DemoSet, spec: ChunkSpec, p: int, batch_size: int
) -> ChunkPairBatch:
  """Samples ``batch_size`` pairs of consecutive chunk windows, uniformly over all valid pairs.

  A pair is an (episode, t) with ``S <= t < length``; every such pair is equally likely (so
  episodes are weighted by their ``length - S``), sampled with replacement. Episodes with
  ``length <= S`` give none. Pure and jittable with ``spec``, ``p`` and ``batch_size`` static.

  Args:
    key: PRNG key.
    demos: DemoSet with ``obs [N, T, obs]``, ``actions [N, T, A]``, ``instruction [N, T, W]``,
      ``length [N]`` (numpy or jax arrays).
    spec: chunk geometry (L, O, S = L - O).
    p: history length, >= 0.
    batch_size: B, >= 1.

  Returns:
    ChunkPairBatch with leading axis B (see its docstring for the shapes).

  Raises:
    ValueError: if no episode is longer than S (checked when ``demos.length`` is concrete; when
      traced, such a batch has all-zero masks and ``episode = t = -1``), or on bad arguments.
  """
  _check_spec(spec, p, batch_size)
  chex.assert_rank([demos.obs, demos.actions, demos.instruction, demos.length], [3, 3, 3, 1])
  chex.assert_equal_shape_prefix([demos.obs, demos.actions, demos.instruction, demos.length], 1)
  chex.assert_equal_shape_prefix([demos.obs, demos.actions, demos.instruction], 2)
  if not isinstance(demos.length, jax.core.Tracer):
    _check_has_pairs(demos.length, spec)
  arrays = DemoSet(
    obs=jnp.asarray(demos.obs),
    actions=jnp.asarray(demos.actions),
    instruction=jnp.asarray(demos.instruction).astype(jnp.int32),
    length=jnp.asarray(demos.length).astype(jnp.int32),
    success=demos.success,
  )
  counts = num_chunk_pairs(arrays.length, spec)  # [N]
  cum = jnp.cumsum(counts)  # [N]
  total = cum[-1] if counts.shape[0] else jnp.zeros((), jnp.int32)
  u = jax.random.randint(key, (batch_size,), 0, jnp.maximum(total, 1))  # [B]
  episode = jnp.clip(jnp.searchsorted(cum, u, side="right"), 0, max(counts.shape[0] - 1, 0))
  episode = episode.astype(jnp.int32)
  t = (spec.S + u - (cum[episode] - counts[episode])).astype(jnp.int32)
  batch = jax.vmap(slice_chunk_pair, (None, 0, 0, None, None))(arrays, episode, t, spec, p)
  valid = total > 0
  return batch.replace(
    history_mask=batch.history_mask * valid,
    target_mask=batch.target_mask * valid,
    episode=jnp.where(valid, batch.episode, -1),
    t=jnp.where(valid, batch.t, -1),
  )


def make_chunk_pair_sampler(demos: DemoSet, spec: ChunkSpec, p: int, batch_size: int):
  """Validates ``demos`` once and returns a jitted ``sample(key) -> ChunkPairBatch``.

  The demonstration arrays are moved to the device once and passed to the compiled sampler as
  arguments (not baked into it as constants).

  Raises:
    ValueError: on invalid demos, or if no episode is longer than ``spec.S``.
  """
  _check_spec(spec, p, batch_size)
  check_demos(demos.as_numpy())
  _check_has_pairs(demos.length, spec)
  arrays = demos.as_jax()
  jitted = jax.jit(sample_chunk_pairs, static_argnums=(2, 3, 4))

  def sample(key) -> ChunkPairBatch:
    return jitted(key, arrays, spec, p, batch_size)

  return sample
