"""Chunk geometry: the zones of a chunk, the overlap-blend weights, the blend and the seam
discrepancy (docs/design.md §1).

Indices are 0-based. Chunk k is requested at control time ``t_k = k*S`` and covers
``[t_k, t_k + L)``. Zones of a chunk: frozen ``[0, d)``, editable ``[d, O)``, future ``[O, L)``.

The helpers (``frozen_mask``, ``blend_weights``, ...) are functions of the static
:class:`ChunkSpec` and return host ``numpy`` constants, usable inside ``jit``. ``blend`` and
``seam_discrepancy`` are pure JAX functions on one pair of chunks; vmap them for batches.
:mod:`cfjax.chunking` (the executors) re-exports every public name here.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class ChunkSpec:
  """Validated chunk geometry; frozen and hashable, so it can be a static jit argument.

  Attributes:
    L: chunk length (>= 1).
    O: overlap between consecutive chunks, ``0 <= O < L``.
    d: inference delay in control steps, ``0 <= d <= min(S, O)``.
  """

  L: int
  O: int
  d: int = 0

  def __post_init__(self):
    for name in ("L", "O", "d"):
      value = getattr(self, name)
      if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"ChunkSpec.{name} must be an int, got {value!r}")
      object.__setattr__(self, name, int(value))  # numpy ints (from files) become Python ints
    if self.L < 1:
      raise ValueError(f"ChunkSpec.L must be >= 1, got L={self.L}")
    if not 0 <= self.O < self.L:
      raise ValueError(f"ChunkSpec.O must satisfy 0 <= O < L={self.L}, got O={self.O}")
    if not 0 <= self.d <= min(self.S, self.O):
      raise ValueError(
        f"ChunkSpec.d must satisfy 0 <= d <= min(S={self.S}, O={self.O}), got d={self.d}"
      )

  @property
  def S(self) -> int:  # pylint: disable=invalid-name
    """Stride: control steps each chunk commits, ``L - O``."""
    return self.L - self.O


SCHEDULES = ("linear", "cosine")


def check_spec(spec) -> None:
  if not isinstance(spec, ChunkSpec):
    raise ValueError(
      f"spec must be a cfjax.chunking.ChunkSpec, got {type(spec).__name__}: {spec!r}"
    )


def check_schedule(schedule) -> None:
  if schedule not in SCHEDULES:
    raise ValueError(f"unknown blend schedule {schedule!r}; allowed: {SCHEDULES}")


# --------------------------------------------------------------------------- zones


def frozen_mask(spec: ChunkSpec) -> np.ndarray:
  """``bool[L]``: True on the frozen zone ``[0, d)``."""
  check_spec(spec)
  return np.arange(spec.L) < spec.d


def editable_mask(spec: ChunkSpec) -> np.ndarray:
  """``bool[L]``: True on the editable zone ``[d, O)``."""
  check_spec(spec)
  j = np.arange(spec.L)
  return (j >= spec.d) & (j < spec.O)


def future_mask(spec: ChunkSpec) -> np.ndarray:
  """``bool[L]``: True on the future zone ``[O, L)``."""
  check_spec(spec)
  return np.arange(spec.L) >= spec.O


def _check_chunk(name: str, chunk, spec: ChunkSpec) -> None:
  shape = tuple(np.shape(chunk))
  if len(shape) != 2 or shape[0] != spec.L:
    raise ValueError(f"{name} must have shape [L={spec.L}, A], got {shape}")


def _check_pair(prev_chunk, new_chunk, spec: ChunkSpec) -> None:
  _check_chunk("prev_chunk", prev_chunk, spec)
  _check_chunk("new_chunk", new_chunk, spec)
  if np.shape(prev_chunk) != np.shape(new_chunk):
    raise ValueError(
      f"prev_chunk and new_chunk must have the same shape [L, A], got "
      f"{tuple(np.shape(prev_chunk))} and {tuple(np.shape(new_chunk))}"
    )


def _shift(chunk: jax.Array, spec: ChunkSpec) -> jax.Array:
  """``[L, A] -> [L, A]``: entry j is ``chunk[j + S]`` for ``j < O`` and 0 on the future zone.

  Aligns an older chunk (or plan) with the new chunk's time axis.
  """
  pad = jnp.zeros((spec.S,) + chunk.shape[1:], chunk.dtype)
  return jnp.concatenate([chunk[spec.S :], pad], axis=0)


def seam_discrepancy(prev_chunk: jax.Array, new_chunk: jax.Array, spec: ChunkSpec) -> jax.Array:
  """Raw (pre-blend) seam discrepancy ``δ_k[j] = c_k[j] - c_{k-1}[j+S]``, ``j < O``.

  Args:
    prev_chunk: ``[L, A]`` raw chunk k-1.
    new_chunk: ``[L, A]`` raw chunk k.
    spec: chunk geometry.

  Returns:
    ``[O, A]`` (empty when O = 0).
  """
  check_spec(spec)
  _check_pair(prev_chunk, new_chunk, spec)
  return new_chunk[: spec.O] - prev_chunk[spec.S :]


# --------------------------------------------------------------------------- weights


def blend_weights(spec: ChunkSpec, schedule: str = "linear") -> np.ndarray:
  """Weights ``w_j`` on the NEW chunk over the overlap, ``float32[O]``.

  ``w_j = 0`` on the frozen zone ``[0, d)``; on the editable zone ``[d, O)`` a ramp from 0 to 1:
  ``r_j = (j - d) / (O - 1 - d)`` when ``O - 1 - d > 0`` and ``r_j = 0`` when the editable zone
  has one entry. ``linear``: ``w_j = r_j``; ``cosine``: ``w_j = (1 - cos(π r_j)) / 2`` (same
  endpoints, zero slope at both ends). For ``d = 0`` and ``linear`` this is the paper's
  Eq. overlap_weight: ``w_j = j/(O-1)`` for O > 1, ``w_0 = 0`` for O = 1, empty for O = 0.
  """
  check_spec(spec)
  check_schedule(schedule)
  j = np.arange(spec.O, dtype=np.float64)
  span = spec.O - 1 - spec.d
  ramp = np.clip((j - spec.d) / span, 0.0, 1.0) if span > 0 else np.zeros_like(j)
  if schedule == "cosine":
    ramp = 0.5 * (1.0 - np.cos(np.pi * ramp))
  return ramp.astype(np.float32)


def chunk_weights(spec: ChunkSpec, schedule: str = "linear") -> np.ndarray:
  """Weights on the NEW chunk over the whole chunk, ``float32[L]``.

  ``blend_weights`` on the overlap ``[0, O)`` and 1 on the future zone ``[O, L)``, so that
  ``plan = w * new + (1 - w) * shift(prev)`` for every position.
  """
  return np.concatenate([blend_weights(spec, schedule), np.ones(spec.L - spec.O, np.float32)])


def combine(
  ref: jax.Array,
  new: jax.Array,
  weights: np.ndarray,
  spec: ChunkSpec,
  frozen_from: jax.Array | None,
) -> jax.Array:
  """Shared plan builder: ``w*new + (1-w)*ref[j+S]``, frozen zone from ``frozen_from[j+S]``."""
  w = jnp.asarray(weights, new.dtype)[:, None]
  plan = w * new + (1.0 - w) * _shift(ref.astype(new.dtype), spec)
  if frozen_from is not None and spec.d > 0:
    frozen = jnp.asarray(frozen_mask(spec))[:, None]
    plan = jnp.where(frozen, _shift(frozen_from.astype(new.dtype), spec), plan)
  return plan


def blend(
  prev_chunk: jax.Array,
  new_chunk: jax.Array,
  spec: ChunkSpec,
  schedule: str = "linear",
  *,
  frozen_from: jax.Array | None = None,
) -> jax.Array:
  """ChunkFlow overlap blend (paper Eq. blend; docs/design.md §1).

  ``plan[j] = w_j new[j] + (1 - w_j) prev[j + S]`` for ``j < O``, ``plan[j] = new[j]`` for
  ``j >= O``, with ``w = blend_weights(spec, schedule)``. O = 0 returns ``new_chunk`` itself.

  Args:
    prev_chunk: ``[L, A]`` the older chunk the overlap is blended against (the previous raw
      chunk in the paper; a previous plan works the same way).
    new_chunk: ``[L, A]`` the new raw chunk.
    spec: chunk geometry.
    schedule: one of ``SCHEDULES``.
    frozen_from: optional ``[L, A]`` previous *plan*. When given (and d > 0), the frozen zone
      ``[0, d)`` takes ``frozen_from[j + S]`` (what was executing during the inference delay)
      instead of ``prev_chunk[j + S]`` (which is what the weight 0 there gives).

  Returns:
    ``[L, A]`` the plan.
  """
  check_spec(spec)
  check_schedule(schedule)
  _check_pair(prev_chunk, new_chunk, spec)
  if frozen_from is not None and np.shape(frozen_from) != np.shape(new_chunk):
    raise ValueError(
      f"frozen_from must have the chunk shape {tuple(np.shape(new_chunk))}, "
      f"got {tuple(np.shape(frozen_from))}"
    )
  if spec.O == 0:
    return new_chunk
  return combine(prev_chunk, new_chunk, chunk_weights(spec, schedule), spec, frozen_from)
