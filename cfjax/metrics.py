"""Evaluation metrics for chunked execution (docs/design.md §4): **metric definition version 1**.

The paper's released code disagrees with itself about several of these metrics; this module
implements the one definition of each that docs/design.md §4 fixes. Any change of definition is a
breaking change and must bump :data:`METRICS_VERSION`.

Notation: executed (post-blend) actions ``ã_t ∈ R^A`` for the valid steps ``t`` of an episode;
raw chunks ``c_k ∈ R^{L×A}``, chunk k requested at time ``k*S`` (so an episode of T steps holds
``K = ceil(T / S)`` chunks); ``Δ`` the backward difference. Per-episode values are averaged over
the episodes where they are defined.

* ``msd1, msd2, msd3``: ``mean_t ||Δ^n ã_t||²`` over the steps where the n-th difference exists,
  i.e. where all of its n+1 samples are valid.
* ``tv_l1``: ``mean_t ||Δã_t||_1`` likewise.
* ``bjump``: mean over valid seams k >= 1 (both chunks k-1 and k valid) and overlap positions
  ``j < O`` of ``||c_k[j] - c_{k-1}[j+S]||_2`` (raw chunks, same absolute time; all O positions
  of a valid seam count, also those past the episode end). Undefined for O = 0.
* ``bratio``: ``bjump / max(mean_t ||ã_t||_2, EPS)`` per episode (the paper's text).
* ``bratio_step``: per valid seam, its own Bjump over ``max(s_k, EPS)`` with
  ``s_k = mean_{1<=j<O} ||c_k[j] - c_k[j-1]||_2`` the mean L2 step inside the new chunk's
  overlap (the released code's normalisation), then averaged over seams. Undefined for O < 2.
* ``hf_ratio``: per episode, per action dimension remove the mean over the valid steps, take the
  length-n DFT of the n valid steps, drop DC and keep the one-sided bins ``1 <= m <= n/2``; the
  ratio of the energy at frequencies ``f_m = m * control_hz / n >= f_c`` over the total, with
  energies summed over dimensions before the ratio. ``f_c = hf_cutoff * control_hz / 2``
  (a fraction of Nyquist, default 0.5; a bin exactly at f_c counts as high), so the ratio does
  not depend on control_hz itself. Bins are Parseval-weighted: each bin below Nyquist counts
  twice (it stands for itself and its mirror) and the Nyquist bin of an even n once, so the
  ratio equals the fraction of the signal's variance in the high band. A signal with zero
  energy after mean removal (constant up to float rounding: ``Σ (ã - mean)² <= (16 eps)² Σ ã²``)
  has ``hf_ratio = 0`` by definition. Undefined for fewer than 2 valid steps.
* ``hf_ratio_delta``: the same on ``Δã`` (n - 1 valid samples).
* ``seam_step``: the executed step across each seam, ``mean_k ||ã_{kS} - ã_{kS-1}||_2`` over
  seams k >= 1 whose two steps are valid. Unlike Bjump it reads only the executed stream, so it
  is defined for every executor, O = 0 included (there the seams are every L steps: the jump
  from one raw chunk's last action to the next one's first); with S = 1 every step is a seam.
* ``seam_step_ratio``: ``seam_step / max(mean_t ||Δã_t||_2, EPS)``: 1 when seams are no larger
  than the other steps. (``seam_step`` and its ratio were added to version 1 without changing
  any other definition.)

Masks. ``mask [B, T]`` marks valid steps; episodes are valid prefixes (checked when the mask is
concrete; under ``jit`` a non-prefix mask is not detected and HF ratios then use the first
``sum(mask)`` steps). Masked HF ratios are computed *exactly* on the valid prefix, not on a
zero-padded signal: zeroing the invalid tail after mean removal and taking the length-T FFT (the
cheap jittable route) would interpolate the spectrum and make an episode's HF ratio depend on
how much padding its batch carries. Instead the length-n DFT of the zeroed signal is computed
with Bluestein's chirp-z algorithm on fixed-size FFTs (n traced, shapes static), which matches
``rfft`` of the prefix to float rounding. Without a mask the plain ``rfft`` is used.
``chunk_mask [B, K]`` marks valid chunks; by default chunk k is valid where step ``k*S`` is.

Undefined values (no valid difference, no valid seam, O too small) are NaN per episode and are
left out of the episode average; a batch value is NaN only when no episode defines it. NaNs in
the inputs propagate. ``EPS = 1e-8`` (action units) guards the two Bratio denominators.

Also here: success rate, the host-side summary of per-episode values (mean, s.e., 95% CI), and
the argument checks shared by the modules built on these definitions. Elsewhere: ARL and
policy-call timing (:mod:`cfjax.timing`), post-hoc filters of executed actions
(:mod:`cfjax.filters`), PSDs for plots (:mod:`cfjax.spectra`), the Markdown results table
(:mod:`cfjax.tables`).
"""

from __future__ import annotations

import functools
import math
import numbers
from typing import Any, Callable, Mapping

from cfjax import _platform  # noqa: F401  (XLA flags before jax)

import chex
import jax
import jax.numpy as jnp
import numpy as np
import scipy.stats

from cfjax import chunking
from cfjax.chunking import ChunkSpec

METRICS_VERSION = 1
EPS = 1e-8
METRIC_KEYS = (
  "msd1",
  "msd2",
  "msd3",
  "tv_l1",
  "bjump",
  "bratio",
  "bratio_step",
  "hf_ratio",
  "hf_ratio_delta",
  "seam_step",
  "seam_step_ratio",
)


# --------------------------------------------------------------------------- validation
# The public checks are shared with cfjax.filters, cfjax.spectra and cfjax.timing.


def _is_tracer(x) -> bool:
  return isinstance(x, jax.core.Tracer)


def check_spec(spec) -> None:
  """Raises unless ``spec`` is a :class:`cfjax.chunking.ChunkSpec`."""
  if not isinstance(spec, ChunkSpec):
    raise ValueError(f"spec must be a cfjax.chunking.ChunkSpec, got {spec!r}")


def _check_static_real(
  name: str, value, low: float, high: float, low_open: bool, high_open: bool
) -> float:
  if isinstance(value, bool) or not isinstance(value, numbers.Real) or _is_tracer(value):
    raise ValueError(f"{name} must be a static Python real number, got {value!r}")
  value = float(value)
  ok_low = value > low if low_open else value >= low
  ok_high = value < high if high_open else value <= high
  if not (math.isfinite(value) and ok_low and ok_high):
    interval = f"{'(' if low_open else '['}{low}, {high}{')' if high_open else ']'}"
    raise ValueError(f"{name} must lie in {interval}, got {name}={value}")
  return value


def _check_hf_cutoff(hf_cutoff) -> float:
  return _check_static_real("hf_cutoff", hf_cutoff, 0.0, 1.0, low_open=True, high_open=False)


def check_control_hz(control_hz) -> float:
  """``control_hz`` as a float, or raises unless it is a static real number > 0."""
  return _check_static_real("control_hz", control_hz, 0.0, math.inf, low_open=True, high_open=True)


def _as_float(x) -> jax.Array:
  x = jnp.asarray(x)
  if not jnp.issubdtype(x.dtype, jnp.floating):
    x = x.astype(jnp.float32)
  return x


def _as_bool(x) -> jax.Array:
  x = jnp.asarray(x)
  return x if x.dtype == jnp.bool_ else x != 0


def check_prefix_mask(mask, what: str = "mask") -> None:
  """Raises when a concrete ``[B, T]`` mask is not a valid prefix per row (no-op under jit)."""
  if _is_tracer(mask):
    return
  m = np.asarray(mask) != 0
  lengths = m.sum(axis=-1)
  prefix = np.arange(m.shape[-1]) < lengths[..., None]
  bad = np.nonzero(np.any(m != prefix, axis=-1))[0]
  if bad.size:
    raise ValueError(
      f"{what} rows must be valid prefixes (episodes are valid prefixes); rows {bad[:8].tolist()}"
      f" have invalid steps before valid ones"
    )


def check_int(owner: str, name: str, value, low: int) -> int:
  """``value`` as an int, or raises (naming ``owner`` and ``name``) unless it is an int >= low."""
  if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
    raise ValueError(f"{owner}: {name} must be an int >= {low}, got {name}={value!r}")
  return int(value)


def _num_chunks(num_steps: int, spec: ChunkSpec) -> int:
  return -(-num_steps // spec.S)


def _check_batch(executed, chunks, spec, mask, chunk_mask):
  """Shape checks of :func:`compute`; returns (B, T, K, A)."""
  check_spec(spec)
  if executed.ndim != 3:
    raise ValueError(f"executed must be [B, T, A], got shape {tuple(executed.shape)}")
  if chunks.ndim != 4:
    raise ValueError(f"chunks must be [B, K, L, A], got shape {tuple(chunks.shape)}")
  b, t, a = executed.shape
  bc, k, l, ac = chunks.shape
  if t < 1 or a < 1:
    raise ValueError(f"executed needs T >= 1 and A >= 1, got shape {tuple(executed.shape)}")
  if bc != b or ac != a:
    raise ValueError(
      f"executed [B, T, A] = {tuple(executed.shape)} and chunks [B, K, L, A] = "
      f"{tuple(chunks.shape)} disagree on B or A"
    )
  if l != spec.L:
    raise ValueError(f"chunks [B, K, L, A] = {tuple(chunks.shape)} has L={l}, spec has L={spec.L}")
  k_expected = _num_chunks(t, spec)
  if k != k_expected:
    raise ValueError(
      f"chunks [B, K, L, A] = {tuple(chunks.shape)} has K={k}; executed [B, T, A] = "
      f"{tuple(executed.shape)} with stride S={spec.S} (spec {spec}) needs "
      f"K = ceil(T/S) = {k_expected} (chunk k starts at step k*S)"
    )
  if mask is not None and tuple(mask.shape) != (b, t):
    raise ValueError(
      f"mask must be [B, T] = {(b, t)} to match executed {tuple(executed.shape)}, got shape "
      f"{tuple(mask.shape)}"
    )
  if chunk_mask is not None and tuple(chunk_mask.shape) != (b, k):
    raise ValueError(
      f"chunk_mask must be [B, K] = {(b, k)} to match chunks {tuple(chunks.shape)}, got shape "
      f"{tuple(chunk_mask.shape)}"
    )
  return b, t, k, a


# --------------------------------------------------------------------------- one episode


def _masked_mean(values: jax.Array, valid: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Mean of ``values`` over ``valid`` (same shape); returns (mean, defined)."""
  count = jnp.sum(valid)
  total = jnp.sum(jnp.where(valid, values, jnp.zeros_like(values)))
  return total / jnp.maximum(count, 1).astype(values.dtype), count > 0


def _differences(x: jax.Array, valid: jax.Array, order: int):
  """``x [T, A]``, ``valid [T]`` -> (Δ^order x ``[T-order, A]``, validity ``[T-order]``)."""
  d, v = x, valid
  for _ in range(order):
    d = d[1:] - d[:-1]
    v = v[1:] & v[:-1]
  return d, v


def _norm(x: jax.Array) -> jax.Array:
  return jnp.sqrt(jnp.sum(jnp.square(x), axis=-1))


def _first_high_bins(max_len: int, hf_cutoff: float) -> np.ndarray:
  """``int32[max_len + 1]``: for each DFT length n, the first bin m with ``f_m >= f_c``.

  ``f_m >= f_c`` ⟺ ``m / n >= hf_cutoff / 2`` ⟺ ``m >= hf_cutoff * n / 2``; computed in float64
  with a 1e-9 tolerance so a bin exactly on the cutoff counts as high.
  """
  n = np.arange(max_len + 1, dtype=np.float64)
  return np.ceil(hf_cutoff * n / 2.0 - 1e-9).astype(np.int32)


_MAX_MASKED_STEPS = 46340  # t² must fit in int32 for the chirp phases


def _check_masked_length(num_steps: int) -> None:
  if num_steps > _MAX_MASKED_STEPS:
    raise ValueError(
      f"masked HF ratios support T <= {_MAX_MASKED_STEPS} steps (int32 chirp phases), got "
      f"T={num_steps}"
    )


def _prefix_dft(xc: jax.Array, n: jax.Array) -> jax.Array:
  """Length-n DFT of ``xc[:n]`` (Bluestein chirp-z; n traced), bins ``m = 0..T-1``.

  ``X_m = Σ_{t<n} x_t e^{-2πi mt/n} = e^{-iπm²/n} Σ_t (x_t e^{-iπt²/n}) e^{iπ(m-t)²/n}``: a
  convolution, done with FFTs of the static size ``M >= 2T - 1``. Phases use ``t² mod 2n`` in
  integers, so they stay exact for long episodes. Entries ``m >= n`` are meaningless.

  Args:
    xc: ``[T, A]`` real signal, zero at and past step n.
    n: ``int32[]`` valid length, ``0 <= n <= T``.

  Returns:
    ``[T, A]`` complex.
  """
  num_steps = xc.shape[0]
  size = 1 << max(0, 2 * num_steps - 2).bit_length()  # >= 2T - 1
  real = xc.dtype
  n_safe = jnp.maximum(n, 1).astype(jnp.int32)
  n_real = n_safe.astype(real)
  t = jnp.arange(num_steps, dtype=jnp.int32)
  chirp = jnp.exp(-1j * (jnp.pi * ((t * t) % (2 * n_safe)).astype(real) / n_real))
  idx = jnp.arange(size, dtype=jnp.int32)
  inside = (idx < num_steps) | (idx > size - num_steps)
  tau = jnp.where(idx < num_steps, idx, size - idx)
  tau = jnp.where(inside, tau, 0)
  kernel = jnp.exp(1j * (jnp.pi * ((tau * tau) % (2 * n_safe)).astype(real) / n_real))
  kernel = jnp.where(inside, kernel, 0)
  conv = jnp.fft.ifft(
    jnp.fft.fft(xc * chirp[:, None], n=size, axis=0) * jnp.fft.fft(kernel)[:, None], axis=0
  )[:num_steps]
  return conv * chirp[:, None]


def _hf_ratio(x: jax.Array, n: jax.Array | None, first_high: np.ndarray):
  """HF ratio of ``x [T, A]`` over its valid prefix (n traced) or all of it (n None).

  Returns (ratio, defined).
  """
  num_steps = x.shape[0]
  if n is None:
    valid = jnp.ones((num_steps,), dtype=bool)
    length = num_steps
  else:
    valid = jnp.arange(num_steps) < n
    length = n
  mean = jnp.sum(jnp.where(valid[:, None], x, 0), axis=0) / jnp.maximum(length, 1).astype(x.dtype)
  xc = jnp.where(valid[:, None], x - mean, 0)
  if n is None:
    spectrum = jnp.fft.rfft(xc, axis=0)
  else:
    spectrum = _prefix_dft(xc, n)
  power = jnp.sum(jnp.square(jnp.real(spectrum)) + jnp.square(jnp.imag(spectrum)), axis=-1)
  m = jnp.arange(power.shape[0])
  in_band = (m >= 1) & (2 * m <= length)
  weight = jnp.where(in_band, jnp.where(2 * m == length, 1.0, 2.0), 0.0).astype(x.dtype)
  high = m >= jnp.asarray(first_high)[length]
  total = jnp.sum(weight * power)
  high_energy = jnp.sum(jnp.where(high, weight * power, 0))
  scale = jnp.sum(jnp.where(valid[:, None], jnp.square(x), 0))
  tol = (16 * jnp.finfo(x.dtype).eps) ** 2
  zero = (jnp.sum(jnp.square(xc)) <= tol * scale) | (total <= 0)
  ratio = jnp.where(zero, jnp.zeros_like(total), high_energy / jnp.where(zero, 1, total))
  return ratio, jnp.asarray(length >= 2)


def _episode(
  executed, chunks, valid, chunk_valid, use_prefix: bool, spec: ChunkSpec, hf_cutoff: float
):
  """Per-episode metric values and definedness (two dicts of scalars)."""
  chex.assert_rank([executed, chunks, valid, chunk_valid], [2, 3, 1, 1])
  num_steps, action_size = executed.shape
  chex.assert_shape(chunks, (None, spec.L, action_size))
  chex.assert_shape(valid, (num_steps,))
  chex.assert_shape(chunk_valid, (chunks.shape[0],))
  values, defined = {}, {}
  for order in (1, 2, 3):
    d, v = _differences(executed, valid, order)
    values[f"msd{order}"], defined[f"msd{order}"] = _masked_mean(jnp.sum(jnp.square(d), -1), v)
  d, v = _differences(executed, valid, 1)
  values["tv_l1"], defined["tv_l1"] = _masked_mean(jnp.sum(jnp.abs(d), -1), v)

  seam_valid = chunk_valid[1:] & chunk_valid[:-1]  # [K-1]
  delta = jax.vmap(lambda p, c: chunking.seam_discrepancy(p, c, spec))(chunks[:-1], chunks[1:])
  seam_norm = _norm(delta)  # [K-1, O]
  if spec.O >= 1:
    values["bjump"], defined["bjump"] = _masked_mean(
      seam_norm, jnp.broadcast_to(seam_valid[:, None], seam_norm.shape)
    )
  else:
    values["bjump"], defined["bjump"] = jnp.zeros((), executed.dtype), jnp.asarray(False)
  mean_norm, any_valid = _masked_mean(_norm(executed), valid)
  values["bratio"] = values["bjump"] / jnp.maximum(mean_norm, EPS)
  defined["bratio"] = defined["bjump"] & any_valid
  if spec.O >= 2:
    steps = _norm(chunks[1:, 1 : spec.O] - chunks[1:, : spec.O - 1])  # [K-1, O-1]
    per_seam = jnp.mean(seam_norm, axis=1) / jnp.maximum(jnp.mean(steps, axis=1), EPS)
    values["bratio_step"], defined["bratio_step"] = _masked_mean(per_seam, seam_valid)
  else:
    values["bratio_step"], defined["bratio_step"] = (
      jnp.zeros((), executed.dtype),
      jnp.asarray(False),
    )

  seam_t = np.arange(1, chunks.shape[0]) * spec.S
  seam_t = seam_t[seam_t < num_steps]
  if seam_t.size:
    step_norm = _norm(d)  # [T-1]: t -> t+1
    values["seam_step"], defined["seam_step"] = _masked_mean(step_norm[seam_t - 1], v[seam_t - 1])
    mean_step, any_step = _masked_mean(step_norm, v)
    values["seam_step_ratio"] = values["seam_step"] / jnp.maximum(mean_step, EPS)
    defined["seam_step_ratio"] = defined["seam_step"] & any_step
  else:
    for key in ("seam_step", "seam_step_ratio"):
      values[key], defined[key] = jnp.zeros((), executed.dtype), jnp.asarray(False)

  first_high = _first_high_bins(num_steps, hf_cutoff)
  n = jnp.sum(valid).astype(jnp.int32) if use_prefix else None
  values["hf_ratio"], defined["hf_ratio"] = _hf_ratio(executed, n, first_high)
  if num_steps >= 2:
    dn = None if n is None else jnp.maximum(n - 1, 0)
    values["hf_ratio_delta"], defined["hf_ratio_delta"] = _hf_ratio(
      executed[1:] - executed[:-1], dn, first_high
    )
  else:
    values["hf_ratio_delta"], defined["hf_ratio_delta"] = (
      jnp.zeros((), executed.dtype),
      jnp.asarray(False),
    )
  return values, defined


def _batch(executed, chunks, spec, mask, chunk_mask, control_hz, hf_cutoff):
  """Validated, vmapped per-episode values; returns (values, defined, has_steps)."""
  executed, chunks = _as_float(executed), _as_float(chunks)
  mask = None if mask is None else _as_bool(mask)
  chunk_mask = None if chunk_mask is None else _as_bool(chunk_mask)
  b, t, k, _ = _check_batch(executed, chunks, spec, mask, chunk_mask)
  check_control_hz(control_hz)
  hf_cutoff = _check_hf_cutoff(hf_cutoff)
  use_prefix = mask is not None
  if mask is None:
    valid = jnp.ones((b, t), dtype=bool)
  else:
    check_prefix_mask(mask)
    _check_masked_length(t)
    valid = mask
  if chunk_mask is None:
    chunk_mask = valid[:, np.arange(k) * spec.S]
  fn = functools.partial(_episode, use_prefix=use_prefix, spec=spec, hf_cutoff=hf_cutoff)
  values, defined = jax.vmap(fn)(executed, chunks, valid, chunk_mask)
  return values, defined, jnp.any(valid, axis=1)


def episode_metrics(
  executed: jax.Array,
  chunks: jax.Array,
  spec: ChunkSpec,
  mask: jax.Array | None = None,
  chunk_mask: jax.Array | None = None,
  hf_cutoff: float = 0.5,
) -> dict[str, jax.Array]:
  """All metrics of ONE episode (vmap it, or use :func:`compute_per_episode`).

  Args:
    executed: ``[T, A]`` executed actions.
    chunks: ``[K, L, A]`` raw chunks, ``K = ceil(T / S)``.
    spec: chunk geometry (static).
    mask: optional ``[T]`` valid-step prefix mask.
    chunk_mask: optional ``[K]`` valid chunks (default: chunk k valid where step k*S is).
    hf_cutoff: HF cutoff as a fraction of Nyquist (static).

  Returns:
    ``{key: float[]}`` for :data:`METRIC_KEYS`; NaN where undefined.
  """
  chex.assert_rank([executed, chunks], [2, 3])
  values, defined, _ = _batch(
    jnp.asarray(executed)[None],
    jnp.asarray(chunks)[None],
    spec,
    None if mask is None else jnp.asarray(mask)[None],
    None if chunk_mask is None else jnp.asarray(chunk_mask)[None],
    10.0,
    hf_cutoff,
  )
  return {key: jnp.where(defined[key][0], values[key][0], jnp.nan) for key in METRIC_KEYS}


def compute_per_episode(
  executed: jax.Array,
  chunks: jax.Array,
  spec: ChunkSpec,
  mask: jax.Array | None = None,
  chunk_mask: jax.Array | None = None,
  control_hz: float = 10.0,
  hf_cutoff: float = 0.5,
) -> dict[str, jax.Array]:
  """Per-episode metrics (definition version 1), for tables that show spread.

  Same arguments as :func:`compute`. Returns ``{key: float[B]}`` for :data:`METRIC_KEYS` plus
  ``num_valid_steps: int32[B]``; NaN where a metric is undefined for an episode (an episode with
  no valid step is NaN everywhere).
  """
  values, defined, _ = _batch(executed, chunks, spec, mask, chunk_mask, control_hz, hf_cutoff)
  out = {key: jnp.where(defined[key], values[key], jnp.nan) for key in METRIC_KEYS}
  if mask is None:
    out["num_valid_steps"] = jnp.full((executed.shape[0],), executed.shape[1], jnp.int32)
  else:
    out["num_valid_steps"] = jnp.sum(_as_bool(mask), axis=1).astype(jnp.int32)
  return out


def compute(
  executed: jax.Array,
  chunks: jax.Array,
  spec: ChunkSpec,
  mask: jax.Array | None = None,
  chunk_mask: jax.Array | None = None,
  control_hz: float = 10.0,
  hf_cutoff: float = 0.5,
) -> dict[str, jax.Array]:
  """Smoothness and seam metrics (definition version 1), averaged over episodes.

  Jittable with ``spec``, ``control_hz`` and ``hf_cutoff`` static (or use :func:`make_compute`).

  Args:
    executed: ``[B, T, A]`` executed (post-blend) actions.
    chunks: ``[B, K, L, A]`` raw chunks, chunk k requested at step ``k*S``; ``K = ceil(T/S)``.
      Pass the spec whose stride is the executor's query period (temporal ensembling: S = 1).
    spec: chunk geometry.
    mask: optional ``[B, T]`` valid steps, a prefix per episode.
    chunk_mask: optional ``[B, K]`` valid chunks; default: chunk k valid where step k*S is.
    control_hz: control rate; ``f_c = hf_cutoff * control_hz / 2`` in Hz (the HF ratio itself
      only depends on the fraction).
    hf_cutoff: HF cutoff as a fraction of Nyquist, in (0, 1].

  Returns:
    ``{key: float[]}`` for :data:`METRIC_KEYS` (mean over the episodes defining each; NaN when
    none does) plus ``num_episodes: int32[]``, the episodes with at least one valid step.

  Raises:
    ValueError: on shapes that disagree (named in the message) or bad parameters.
  """
  values, defined, has_steps = _batch(
    executed, chunks, spec, mask, chunk_mask, control_hz, hf_cutoff
  )
  out = {}
  for key in METRIC_KEYS:
    mean, any_defined = _masked_mean(values[key], defined[key])
    out[key] = jnp.where(any_defined, mean, jnp.nan)
  out["num_episodes"] = jnp.sum(has_steps).astype(jnp.int32)
  return out


def make_compute(
  spec: ChunkSpec, *, control_hz: float = 10.0, hf_cutoff: float = 0.5, per_episode: bool = False
) -> Callable[..., dict[str, jax.Array]]:
  """Jitted ``fn(executed, chunks, mask=None, chunk_mask=None) -> dict`` with static config.

  ``per_episode`` selects :func:`compute_per_episode` instead of :func:`compute`. One function
  per static config (cached), so its compilation is shared by every caller in the process and,
  with JAX's persistent compilation cache, across processes. Under jit a mask is not checked to
  be a prefix (:func:`check_prefix_mask` checks a concrete one).
  """
  check_spec(spec)
  return _jitted_compute(
    spec, check_control_hz(control_hz), _check_hf_cutoff(hf_cutoff), bool(per_episode)
  )


@functools.lru_cache(maxsize=256)
def _jitted_compute(spec: ChunkSpec, control_hz: float, hf_cutoff: float, per_episode: bool):
  base = compute_per_episode if per_episode else compute

  def fn(executed, chunks, mask=None, chunk_mask=None):
    return base(executed, chunks, spec, mask, chunk_mask, control_hz, hf_cutoff)

  return jax.jit(fn)


def metric_spec(spec: ChunkSpec, query_period: int) -> ChunkSpec:
  """The geometry the seam metrics use for an executor querying every ``query_period`` steps.

  Chunk k then starts at ``k * query_period``, so consecutive chunks overlap on
  ``L - query_period`` steps (temporal ensembling: ``query_period = 1``, overlap ``L - 1``).
  Returns ``spec`` itself when ``query_period == spec.S``; the delay d is irrelevant to metrics.
  """
  check_spec(spec)
  if (
    isinstance(query_period, bool)
    or not isinstance(query_period, numbers.Integral)
    or not (1 <= query_period <= spec.L)
  ):
    raise ValueError(f"query_period must be an int in [1, L={spec.L}], got {query_period!r}")
  if int(query_period) == spec.S:
    return spec
  return ChunkSpec(L=spec.L, O=spec.L - int(query_period))


def compute_trajectory(
  traj, spec: ChunkSpec, control_hz: float = 10.0, hf_cutoff: float = 0.5, per_episode: bool = False
) -> dict[str, jax.Array]:
  """:func:`compute` (or :func:`compute_per_episode`) on a ``cfjax.rollouts.Trajectory``.

  Uses ``traj.actions [B, T, A]``, ``traj.chunks [B, K, L, A]``, ``traj.valid [B, T]``,
  ``traj.chunk_valid [B, K]`` and the seam geometry ``metric_spec(spec, traj.query_period)``.
  Success rate and ARL are separate (:func:`success_rate` on ``traj.success``,
  :func:`cfjax.timing.arl`).
  """
  mspec = metric_spec(spec, traj.query_period)
  base = compute_per_episode if per_episode else compute
  return base(traj.actions, traj.chunks, mspec, traj.valid, traj.chunk_valid, control_hz, hf_cutoff)


def hf_ratio(signal: jax.Array, hf_cutoff: float = 0.5, mask: jax.Array | None = None) -> jax.Array:
  """HF energy ratio of one signal (definition in the module docstring).

  Args:
    signal: ``[T, A]`` (one episode; vmap for batches).
    hf_cutoff: cutoff as a fraction of Nyquist, in (0, 1] (static).
    mask: optional ``[T]`` valid-step prefix mask.

  Returns:
    ``float[]``; 0 for zero energy, NaN for fewer than 2 valid steps.
  """
  chex.assert_rank(signal, 2)
  signal = _as_float(signal)
  hf_cutoff = _check_hf_cutoff(hf_cutoff)
  num_steps = signal.shape[0]
  if mask is None:
    n = None
  else:
    chex.assert_shape(mask, (num_steps,))
    check_prefix_mask(jnp.asarray(mask)[None])
    _check_masked_length(num_steps)
    n = jnp.sum(_as_bool(mask)).astype(jnp.int32)
  ratio, defined = _hf_ratio(signal, n, _first_high_bins(num_steps, hf_cutoff))
  return jnp.where(defined, ratio, jnp.nan)


def ci95_halfwidth(std: float, n: int) -> float:
  """Half-width of the two-sided 95% confidence interval of a mean of ``n`` samples with
  sample std ``std`` (Student t with ``n - 1`` degrees of freedom); NaN for ``n < 2``."""
  if n < 2:
    return float("nan")
  return float(scipy.stats.t.ppf(0.975, n - 1) * std / math.sqrt(n))


def summarize(per_episode: Mapping[str, Any]) -> dict[str, dict[str, float]]:
  """Host-side mean / std / standard error / 95% CI / count of per-sample values, NaNs out.

  Args:
    per_episode: ``{key: [B]}``, e.g. from :func:`compute_per_episode` (or one value per seed).

  Returns:
    ``{key: {"mean", "std", "sem", "ci95", "n"}}``: std with ddof=1 where n >= 2, else 0;
    ``ci95`` the half-width of :func:`ci95_halfwidth` (NaN where n < 2).
  """
  out = {}
  for key, value in per_episode.items():
    v = np.asarray(value, dtype=np.float64).reshape(-1)
    v = v[~np.isnan(v)]
    n = int(v.size)
    mean = float(v.mean()) if n else float("nan")
    std = float(v.std(ddof=1)) if n >= 2 else 0.0
    out[key] = {
      "mean": mean,
      "std": std,
      "sem": std / math.sqrt(n) if n else float("nan"),
      "ci95": ci95_halfwidth(std, n),
      "n": n,
    }
  return out


# --------------------------------------------------------------------------- success


def chain_lengths(completed, num_subtasks: int) -> dict[str, np.ndarray]:
  """CALVIN's columns from the subtasks each episode completed in a row (host side).

  Args:
    completed: ``[B]`` subtasks completed in a row (an env's ``metrics["completed"]``).
    num_subtasks: the chain's length (5 in CALVIN and arm_chain).

  Returns:
    ``{"avg_len": [B] completed, "len>=k": [B] 0/1 for k = 1 .. num_subtasks}``: their
    means are the average completed length (Avg. Len) and the rate of completing at least k.
  """
  num_subtasks = check_int("chain_lengths", "num_subtasks", num_subtasks, 1)
  c = np.asarray(completed, np.float64).reshape(-1)
  if np.any((c < 0) | (c > num_subtasks)):
    raise ValueError(f"completed must lie in [0, num_subtasks={num_subtasks}], got {c}")
  out = {"avg_len": c}
  out.update({f"len>={k}": (c >= k).astype(np.float64) for k in range(1, num_subtasks + 1)})
  return out


def success_rate(success: jax.Array, mask: jax.Array | None = None) -> jax.Array:
  """Fraction of successful episodes.

  Args:
    success: ``[B]`` 0/1 (float or bool; the env's latched success).
    mask: optional ``[B]`` episodes to count.

  Returns:
    ``float[]``; NaN when no episode counts.
  """
  chex.assert_rank(success, 1)
  success = _as_float(success)
  valid = jnp.ones(success.shape, bool) if mask is None else _as_bool(mask)
  if mask is not None:
    chex.assert_equal_shape([success, valid])
  mean, defined = _masked_mean(success, valid)
  return jnp.where(defined, mean, jnp.nan)
