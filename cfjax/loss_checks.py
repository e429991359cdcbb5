"""Shape and value checks shared by the loss modules (:mod:`cfjax.losses`,
:mod:`cfjax.rl_losses`), and their masked reductions.

Shape errors raise :class:`ShapeError`, a ``ValueError`` (project rule) that is also an
``AssertionError`` (what ``chex`` raises), naming the argument and the expected shape.
"""

from __future__ import annotations

import math
import numbers
from typing import Any, Callable

from cfjax import _platform  # noqa: F401  (sets XLA_FLAGS before jax is imported)

import chex
import jax
import jax.numpy as jnp

from cfjax.chunking import ChunkSpec

Metrics = dict[str, jax.Array]

# ----------------------------------------------------------------------------------------------
# Checks and helpers.


class ShapeError(ValueError, AssertionError):
  """Bad array shape or rank; a ValueError that ``except AssertionError`` (chex) also catches."""


def expect(fn_name: str, what: str, assertion: Callable[..., Any], *args, **kwargs) -> None:
  """Runs a chex assertion; re-raises its failure as a ShapeError naming the argument."""
  try:
    assertion(*args, **kwargs)
  except AssertionError as err:
    raise ShapeError(f"{fn_name}: {what}. ({err})") from None


def chunk_and_mask(fn_name: str, chunk: jax.Array, mask: jax.Array, name: str = "chunk"):
  """Checks ``chunk [L, A]`` and ``mask [L]``."""
  expect(
    fn_name, f"{name} must be [L, A], got shape {jnp.shape(chunk)}", chex.assert_rank, chunk, 2
  )
  expect(
    fn_name,
    f"mask must be [L] = [{jnp.shape(chunk)[0]}], got shape {jnp.shape(mask)}",
    chex.assert_shape,
    mask,
    (jnp.shape(chunk)[0],),
  )


def same_shape(fn_name: str, names: tuple[str, ...], arrays: tuple[jax.Array, ...]) -> None:
  shapes = ", ".join(f"{n}={tuple(jnp.shape(a))}" for n, a in zip(names, arrays))
  expect(
    fn_name,
    f"{', '.join(names)} must have the same shape, got {shapes}",
    chex.assert_equal_shape,
    list(arrays),
  )


def check_real(fn_name: str, name: str, value, *, low=None, high=None, low_open=False) -> None:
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


def check_spec(fn_name: str, spec) -> None:
  if not isinstance(spec, ChunkSpec):
    raise ValueError(f"{fn_name}: spec must be a cfjax.chunking.ChunkSpec, got {spec!r}")


def fmask(mask: jax.Array, like: jax.Array) -> jax.Array:
  return jnp.asarray(mask).astype(jnp.result_type(like, jnp.float32))


def left_mask(fn_name: str, x: jax.Array, mask: jax.Array) -> jax.Array:
  """``mask`` as float, reshaped to broadcast against ``x`` from the left."""
  if tuple(jnp.shape(x))[: jnp.ndim(mask)] != tuple(jnp.shape(mask)):
    raise ShapeError(
      f"{fn_name}: mask shape {tuple(jnp.shape(mask))} must be a leading part "
      f"of the value shape {tuple(jnp.shape(x))}"
    )
  m = fmask(mask, x)
  return jnp.broadcast_to(m.reshape(m.shape + (1,) * (jnp.ndim(x) - m.ndim)), jnp.shape(x))


def masked_sum(x: jax.Array, mask: jax.Array) -> jax.Array:
  """``Σ x·mask``; ``mask`` broadcasts against ``x`` from the left ([L] against [L, A]).

  Masked-out entries are dropped with ``where``, so inf/NaN in padded values never reach the
  sum; an upstream op that produced them may still back-propagate NaN, so keep padding finite.
  """
  m = left_mask("masked_sum", x, mask)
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
  m = left_mask("masked_mean", x, mask)
  den = jnp.sum(m)
  safe_den = jnp.where(den > 0, den, 1.0)
  return jnp.where(den > 0, jnp.sum(jnp.where(m > 0, x * m, 0.0)) / safe_den, 0.0)


def batch_mean(
  per_example: Callable[..., tuple[jax.Array, Metrics]], *arrays
) -> tuple[jax.Array, Metrics]:
  """vmaps a per-example ``(loss, metrics)`` function over axis 0 and averages over the batch."""
  losses, metrics = jax.vmap(per_example)(*arrays)
  return jnp.mean(losses), {k: jnp.mean(v) for k, v in metrics.items()}


def batch_dim(
  fn_name: str, names: tuple[str, ...], arrays: tuple[jax.Array, ...], ranks: tuple[int, ...]
) -> None:
  for n, a, r in zip(names, arrays, ranks):
    expect(
      fn_name,
      f"{n} must have rank {r} (leading batch axis), got shape {jnp.shape(a)}",
      chex.assert_rank,
      a,
      r,
    )
  sizes = {n: jnp.shape(a)[0] for n, a in zip(names, arrays)}
  if len(set(sizes.values())) > 1:
    raise ShapeError(f"{fn_name}: batch sizes differ: {sizes}")
