"""Policy-call timing and the Average Reasoning Latency (docs/design.md §4: ARL)."""

from __future__ import annotations

import time
from typing import Any, Callable, Sequence

import jax
import numpy as np

from cfjax import metrics
from cfjax.chunking import ChunkSpec


def arl(call_times_s, spec: ChunkSpec) -> float:
  """Average Reasoning Latency ``Σ_c T_c / Σ_c |a_c|``, ``|a_1| = L``, ``|a_c| = S`` (c >= 2).

  Args:
    call_times_s: ``[C]`` wall seconds of the C policy calls of one episode, or ``[N, C]`` for N
      episodes (each row restarts with a first call worth L actions). For a batched call, T_c is
      the wall time of the whole call, so this is the latency every stream sees; divide by the
      batch size for the amortised compute per action. For an executor that queries every step
      (temporal ensembling) pass the spec with S = 1.
    spec: chunk geometry.

  Returns:
    Seconds per executed action.
  """
  metrics.check_spec(spec)
  times = np.asarray(call_times_s, dtype=np.float64)
  if times.ndim not in (1, 2) or times.shape[-1] < 1:
    raise ValueError(f"call_times_s must be [C] or [N, C] with C >= 1, got shape {times.shape}")
  if not np.all(np.isfinite(times)) or np.any(times < 0):
    raise ValueError(f"call_times_s must be finite and >= 0, got {times}")
  rows = times.reshape(-1, times.shape[-1])
  num_actions = rows.shape[0] * (spec.L + (rows.shape[1] - 1) * spec.S)
  return float(rows.sum() / num_actions)


def time_policy_calls(
  fn: Callable[..., Any], args: Sequence[Any], n: int, warmup: int = 1
) -> np.ndarray:
  """Wall time of ``fn(*args)`` per call, each waited for with ``jax.block_until_ready``.

  Args:
    fn: the policy call (jitted, normally).
    args: its positional arguments.
    n: timed calls (>= 1).
    warmup: untimed calls first (compilation, caches), >= 0.

  Returns:
    ``float64[n]`` seconds.
  """
  if isinstance(n, bool) or not isinstance(n, int) or n < 1:
    raise ValueError(f"n must be an int >= 1, got n={n!r}")
  if isinstance(warmup, bool) or not isinstance(warmup, int) or warmup < 0:
    raise ValueError(f"warmup must be an int >= 0, got warmup={warmup!r}")
  for _ in range(warmup):
    jax.block_until_ready(fn(*args))
  times = np.empty((n,), np.float64)
  for i in range(n):
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    times[i] = time.perf_counter() - start
  return times
