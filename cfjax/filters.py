"""Post-hoc filters of executed actions along time (numpy / scipy; the paper's filter table).

Each filter maps one episode's valid prefix, float64 ``[n, A]``, to ``[n, A]`` along time;
:func:`apply_filter` runs one of :data:`FILTERS` over a batch of episodes, each episode's valid
prefix on its own.
"""

from __future__ import annotations

import inspect
import numbers
from typing import Callable

import numpy as np
from scipy import interpolate as sp_interpolate
from scipy import signal as sp_signal

from cfjax import metrics
from cfjax.chunking import LinearFilter


def savgol(
  x: np.ndarray, control_hz: float, window_length: int = 5, polyorder: int = 2, mode: str = "interp"
) -> np.ndarray:
  """Savitzky–Golay smoothing (``scipy.signal.savgol_filter``) of ``x [n, A]`` along time."""
  del control_hz  # in steps
  window_length = metrics.check_int("savgol", "window_length", window_length, 1)
  polyorder = metrics.check_int("savgol", "polyorder", polyorder, 0)
  if polyorder >= window_length:
    raise ValueError(f"savgol: polyorder={polyorder} must be < window_length={window_length}")
  if window_length > x.shape[0]:
    raise ValueError(
      f"savgol: window_length={window_length} is longer than the episode ({x.shape[0]} valid steps)"
    )
  modes = ("mirror", "constant", "nearest", "wrap", "interp")
  if mode not in modes:
    raise ValueError(f"savgol: mode={mode!r} is not one of {modes}")
  return sp_signal.savgol_filter(x, window_length, polyorder, axis=0, mode=mode)


def butterworth(
  x: np.ndarray, control_hz: float, cutoff_hz: float = 2.5, order: int = 2
) -> np.ndarray:
  """Zero-phase Butterworth low-pass (``scipy.signal.butter`` + ``sosfiltfilt``) along time.

  ``cutoff_hz`` in Hz, ``0 < cutoff_hz < control_hz / 2`` (Nyquist). Default 2.5 Hz: the lower
  edge of the paper's HF band at 10 Hz control.
  """
  order = metrics.check_int("butterworth", "order", order, 1)
  nyquist = control_hz / 2.0
  if (
    isinstance(cutoff_hz, bool)
    or not isinstance(cutoff_hz, numbers.Real)
    or not 0.0 < float(cutoff_hz) < nyquist
  ):
    raise ValueError(
      f"butterworth: cutoff_hz={cutoff_hz!r} must lie in (0, Nyquist = control_hz/2 = {nyquist})"
    )
  sos = sp_signal.butter(order, float(cutoff_hz), btype="low", fs=control_hz, output="sos")
  # sosfiltfilt's default edge padding; the episode must be longer than it.
  padlen = 3 * (2 * len(sos) + 1 - min(int((sos[:, 2] == 0).sum()), int((sos[:, 5] == 0).sum())))
  if x.shape[0] <= padlen:
    raise ValueError(
      f"butterworth: order={order} pads {padlen} steps at each edge and needs an episode longer "
      f"than that, got {x.shape[0]} valid steps"
    )
  return sp_signal.sosfiltfilt(sos, x, axis=0)


def smoothing_spline(x: np.ndarray, control_hz: float, lam: float | None = None) -> np.ndarray:
  """Cubic smoothing spline (``scipy.interpolate.make_smoothing_spline``) per action dimension.

  Abscissa: time in seconds (``t / control_hz``). ``lam`` is the curvature penalty λ (>= 0);
  None picks it per dimension by generalised cross-validation. Needs >= 5 valid steps.
  """
  if lam is not None and (
    isinstance(lam, bool) or not isinstance(lam, numbers.Real) or not float(lam) >= 0.0
  ):
    raise ValueError(f"smoothing_spline: lam must be None or a real >= 0, got lam={lam!r}")
  if x.shape[0] < 5:
    raise ValueError(
      f"smoothing_spline: needs at least 5 valid steps per episode, got {x.shape[0]}"
    )
  t = np.arange(x.shape[0], dtype=np.float64) / control_hz
  out = np.empty_like(x)
  for a in range(x.shape[1]):
    out[:, a] = sp_interpolate.make_smoothing_spline(t, x[:, a], lam=lam)(t)
  return out


def knot_spline(x: np.ndarray, control_hz: float, knot_every: int = 4) -> np.ndarray:
  """Cubic interpolating spline (``scipy.interpolate.CubicSpline``, not-a-knot) through every
  ``knot_every``-th step (and the last step), evaluated at every step."""
  del control_hz  # knots in steps
  knot_every = metrics.check_int("knot_spline", "knot_every", knot_every, 1)
  n = x.shape[0]
  if knot_every > n - 1:
    raise ValueError(
      f"knot_spline: knot_every={knot_every} leaves fewer than 2 knots in an episode of {n} "
      f"valid steps (need knot_every <= n - 1 = {n - 1})"
    )
  knots = np.arange(0, n, knot_every)
  if knots[-1] != n - 1:
    knots = np.append(knots, n - 1)
  return sp_interpolate.CubicSpline(knots, x[knots], axis=0)(np.arange(n))


FILTERS: dict[str, Callable[..., np.ndarray]] = {
  "savgol": savgol,
  "butterworth": butterworth,
  "smoothing_spline": smoothing_spline,
  "knot_spline": knot_spline,
}


def apply_filter(name: str, executed, mask=None, control_hz: float = 10.0, **params) -> np.ndarray:
  """Post-hoc filter of executed actions along time (numpy in, numpy out).

  Args:
    name: a key of :data:`FILTERS` (``savgol``, ``butterworth``, ``smoothing_spline``,
      ``knot_spline``).
    executed: ``[B, T, A]`` (or ``[T, A]``) executed actions.
    mask: optional ``[B, T]`` (or ``[T]``) valid-step prefix mask; each episode's valid prefix is
      filtered on its own, steps past it are returned unchanged, empty episodes untouched.
    control_hz: control rate (Butterworth cutoff and spline abscissa are in Hz / seconds).
    **params: the filter's parameters (see each filter).

  Returns:
    float64 array of ``executed``'s shape.

  Raises:
    ValueError: unknown filter or parameter, or a parameter the data cannot take (window
      longer than an episode, cutoff at or above Nyquist, ...), named in the message.
  """
  if name not in FILTERS:
    raise ValueError(f"unknown filter {name!r}; choose one of {sorted(FILTERS)}")
  fn = FILTERS[name]
  allowed = [p for p in inspect.signature(fn).parameters if p not in ("x", "control_hz")]
  unknown = sorted(set(params) - set(allowed))
  if unknown:
    raise ValueError(f"filter {name!r} got unknown parameters {unknown}; allowed: {allowed}")
  control_hz = metrics.check_control_hz(control_hz)
  x = np.asarray(executed, dtype=np.float64)
  single = x.ndim == 2
  if single:
    x = x[None]
  if x.ndim != 3:
    raise ValueError(f"executed must be [B, T, A] or [T, A], got shape {np.shape(executed)}")
  if mask is None:
    lengths = np.full((x.shape[0],), x.shape[1])
  else:
    m = np.asarray(mask) != 0
    if single:
      m = m[None]
    if m.shape != x.shape[:2]:
      raise ValueError(
        f"mask shape {np.shape(mask)} does not match executed {np.shape(executed)} on [B, T]"
      )
    metrics.check_prefix_mask(m)
    lengths = m.sum(axis=1)
  out = x.copy()
  for i, n in enumerate(lengths):
    if n == 0:
      continue
    try:
      out[i, :n] = fn(x[i, :n], control_hz, **params)
    except ValueError as err:
      raise ValueError(f"episode {i}: {err}") from err
  return out[0] if single else out


# ----------------------------------------------------------------------------------------------
# Causal designs, run online inside the rollout (closed loop): chunking.LinearFilter.


def causal_savgol(control_hz: float, window_length: int = 5, polyorder: int = 2) -> LinearFilter:
  """Savitzky–Golay at the window's newest end: the polynomial of degree ``polyorder`` fit to
  the last ``window_length`` actions, evaluated at the newest (``scipy.signal.savgol_coeffs``,
  ``pos = window_length - 1``); an FIR filter."""
  del control_hz  # in steps
  window_length = metrics.check_int("causal_savgol", "window_length", window_length, 1)
  polyorder = metrics.check_int("causal_savgol", "polyorder", polyorder, 0)
  if polyorder >= window_length:
    raise ValueError(
      f"causal_savgol: polyorder={polyorder} must be < window_length={window_length}"
    )
  coeffs = sp_signal.savgol_coeffs(window_length, polyorder, pos=window_length - 1, use="dot")
  return LinearFilter("savgol", tuple(float(c) for c in coeffs[::-1]))


def causal_butterworth(control_hz: float, cutoff_hz: float = 2.5, order: int = 2) -> LinearFilter:
  """Butterworth low-pass, causal (``scipy.signal.butter``; one pass, so it lags, unlike the
  zero-phase offline :func:`butterworth`)."""
  order = metrics.check_int("causal_butterworth", "order", order, 1)
  nyquist = control_hz / 2.0
  if (
    isinstance(cutoff_hz, bool)
    or not isinstance(cutoff_hz, numbers.Real)
    or not 0.0 < float(cutoff_hz) < nyquist
  ):
    raise ValueError(
      f"causal_butterworth: cutoff_hz={cutoff_hz!r} must lie in (0, Nyquist = {nyquist})"
    )
  b, a = sp_signal.butter(order, float(cutoff_hz), btype="low", fs=control_hz)
  return LinearFilter(
    "butterworth", tuple(float(v) for v in b / a[0]), tuple(float(v) for v in a[1:] / a[0])
  )


def causal_spline(control_hz: float, window_length: int = 8, lam: float = 0.01) -> LinearFilter:
  """Cubic smoothing spline (``scipy.interpolate.make_smoothing_spline``, penalty ``lam`` on
  time in seconds) through the last ``window_length`` actions, evaluated at the newest. The
  spline is linear in the data, so this is an FIR filter: its coefficients are the spline of
  each unit vector at the window's end."""
  window_length = metrics.check_int("causal_spline", "window_length", window_length, 5)
  if isinstance(lam, bool) or not isinstance(lam, numbers.Real) or not float(lam) >= 0.0:
    raise ValueError(f"causal_spline: lam must be a real >= 0, got lam={lam!r}")
  t = np.arange(window_length, dtype=np.float64) / control_hz
  eye = np.eye(window_length)
  coeffs = np.array(
    [
      sp_interpolate.make_smoothing_spline(t, eye[i], lam=float(lam))(t[-1])
      for i in range(window_length)
    ]
  )
  return LinearFilter("spline", tuple(float(c) for c in coeffs[::-1]))


CAUSAL_FILTERS: dict[str, Callable[..., LinearFilter]] = {
  "savgol": causal_savgol,
  "butterworth": causal_butterworth,
  "spline": causal_spline,
}


def causal_filter(name: str, control_hz: float = 10.0, **params) -> LinearFilter:
  """The causal design ``name`` (a key of :data:`CAUSAL_FILTERS`) for
  ``chunking.make_executor(..., post_filter=...)``; ``params`` are the design's."""
  if name not in CAUSAL_FILTERS:
    raise ValueError(f"unknown causal filter {name!r}; choose one of {sorted(CAUSAL_FILTERS)}")
  fn = CAUSAL_FILTERS[name]
  allowed = [p for p in inspect.signature(fn).parameters if p != "control_hz"]
  unknown = sorted(set(params) - set(allowed))
  if unknown:
    raise ValueError(f"causal filter {name!r} got unknown parameters {unknown}; allowed: {allowed}")
  return fn(metrics.check_control_hz(control_hz), **params)
