"""Power spectral densities of executed actions and their differences, for plots."""

from __future__ import annotations

import math

import numpy as np
from scipy import signal as sp_signal

from cfjax import metrics


def psd(
  signal,
  control_hz: float = 10.0,
  order: int = 0,
  mask=None,
  nperseg: int | None = None,
  return_sem: bool = False,
):
  """Welch power spectral density of the actions or of their differences, for plots.

  Per episode (valid prefix) and action dimension: ``Δ^order`` (differences per control step,
  not divided by dt), ``scipy.signal.welch`` (Hann window, constant detrend, density scaling,
  50% overlap), then the mean over episodes and dimensions.

  Args:
    signal: ``[T, A]`` or ``[B, T, A]``.
    control_hz: sample rate in Hz.
    order: 0 (actions), 1 (Δã), 2 (Δ²ã) or 3 (Δ³ã).
    mask: optional ``[T]`` / ``[B, T]`` valid-step prefix mask.
    nperseg: Welch segment length (one grid for all episodes); default
      ``min(64, shortest differenced episode)``.
    return_sem: also return the standard error over episode × dimension spectra.

  Returns:
    ``(freqs [F], power [F])`` or ``(freqs, power, sem)``, numpy float64; power in units² / Hz.
  """
  control_hz = metrics.check_control_hz(control_hz)
  if isinstance(order, bool) or order not in (0, 1, 2, 3):
    raise ValueError(f"order must be 0, 1, 2 or 3, got order={order!r}")
  x = np.asarray(signal, dtype=np.float64)
  if x.ndim == 2:
    x = x[None]
    m = None if mask is None else (np.asarray(mask) != 0)[None]
  else:
    m = None if mask is None else np.asarray(mask) != 0
  if x.ndim != 3:
    raise ValueError(f"signal must be [T, A] or [B, T, A], got shape {np.shape(signal)}")
  if m is not None:
    if m.shape != x.shape[:2]:
      raise ValueError(f"mask shape {np.shape(mask)} does not match signal {np.shape(signal)}")
    metrics.check_prefix_mask(m)
    lengths = m.sum(axis=1)
  else:
    lengths = np.full((x.shape[0],), x.shape[1])
  diff_lengths = np.maximum(lengths - order, 0)
  usable = diff_lengths >= 2
  if not usable.any():
    raise ValueError(
      f"psd needs an episode with at least {order + 2} valid steps for order={order}; "
      f"valid lengths are {lengths.tolist()}"
    )
  shortest = int(diff_lengths[usable].min())
  if nperseg is None:
    nperseg = min(64, shortest)
  nperseg = metrics.check_int("psd", "nperseg", nperseg, 2)
  if nperseg > shortest:
    raise ValueError(
      f"psd: nperseg={nperseg} is longer than the shortest differenced episode ({shortest} "
      f"samples at order={order})"
    )
  spectra = []
  freqs = None
  for i in np.nonzero(usable)[0]:
    d = np.diff(x[i, : lengths[i]], n=order, axis=0)
    freqs, p = sp_signal.welch(
      d, fs=control_hz, nperseg=nperseg, axis=0, detrend="constant", scaling="density"
    )
    spectra.append(p.T)  # [A, F]
  spectra = np.concatenate(spectra, axis=0)  # [episodes*A, F]
  power = spectra.mean(axis=0)
  if not return_sem:
    return freqs, power
  count = spectra.shape[0]
  sem = spectra.std(axis=0, ddof=1) / math.sqrt(count) if count >= 2 else np.zeros_like(power)
  return freqs, power, sem
