"""Tests of cfjax.filters: post-hoc filters smooth, keep lengths and refuse bad parameters."""

import numpy as np
import pytest
from absl.testing import parameterized

from cfjax import filters


def _noisy(batch=2, num_steps=50, seed=0):
  rng = np.random.default_rng(seed)
  t = np.arange(num_steps) / 10.0
  clean = np.stack([np.sin(2 * np.pi * 0.5 * t), np.cos(2 * np.pi * 0.3 * t)], -1)
  return clean[None] + 0.2 * rng.normal(size=(batch, num_steps, 2))


def _msd2(x):
  return float(np.mean(np.sum(np.diff(x, n=2, axis=-2) ** 2, -1)))


class FilterTest(parameterized.TestCase):
  @parameterized.parameters(
    ("savgol", {"window_length": 7, "polyorder": 2}),
    ("butterworth", {"cutoff_hz": 1.5, "order": 2}),
    ("smoothing_spline", {}),
    ("knot_spline", {"knot_every": 4}),
  )
  def test_reduces_msd2_and_keeps_length(self, name, params):
    x = _noisy()
    y = filters.apply_filter(name, x, **params)
    assert y.shape == x.shape
    assert _msd2(y) < 0.5 * _msd2(x), (name, _msd2(y), _msd2(x))
    # Per-episode valid lengths: the prefix is filtered alone, the tail left unchanged.
    mask = np.arange(50)[None] < np.array([[50], [30]])
    ym = filters.apply_filter(name, x, mask=mask, **params)
    np.testing.assert_allclose(ym[0], y[0])
    np.testing.assert_allclose(ym[1, :30], filters.apply_filter(name, x[1, :30], **params))
    np.testing.assert_array_equal(ym[1, 30:], x[1, 30:])

  @parameterized.parameters(
    ("savgol", {"window_length": 61}, "window_length=61"),
    ("savgol", {"window_length": 5, "polyorder": 5}, "polyorder=5"),
    ("butterworth", {"cutoff_hz": 5.0}, "cutoff_hz=5.0"),
    ("butterworth", {"cutoff_hz": 1.0, "order": 20}, "order=20"),
    ("smoothing_spline", {"lam": -1.0}, "lam"),
    ("knot_spline", {"knot_every": 50}, "knot_every=50"),
    ("savgol", {"window": 5}, "unknown parameters"),
    ("median", {}, "unknown filter"),
  )
  def test_bad_parameters(self, name, params, match):
    with pytest.raises(ValueError, match=match):
      filters.apply_filter(name, _noisy(), **params)


# ----------------------------------------------------------------------------------------------
# Causal designs and the closed-loop executors that run them.


def test_causal_designs_by_hand():
  # Savitzky-Golay 5/2 evaluated at the newest sample: (31, 9, -3, -5, 3) / 35, newest first.
  sg = filters.causal_filter("savgol")
  np.testing.assert_allclose(sg.b, np.array([31, 9, -3, -5, 3]) / 35, atol=1e-12)
  assert sg.a == ()
  # Butterworth order 2 at a quarter of the sample rate: b = (1, 2, 1) / (2 + sqrt 2),
  # a = (1, 0, 3 - 2 sqrt 2) / ... normalised: a_1 = 0, a_2 = (2 - sqrt 2) / (2 + sqrt 2).
  bw = filters.causal_filter("butterworth", control_hz=10.0, cutoff_hz=2.5)
  np.testing.assert_allclose(bw.b, np.array([1, 2, 1]) / (2 + np.sqrt(2)), atol=1e-12)
  np.testing.assert_allclose(bw.a, [0.0, (2 - np.sqrt(2)) / (2 + np.sqrt(2))], atol=1e-12)
  # A smoothing spline reproduces straight lines (no curvature to penalise): the FIR weights
  # sum to 1 and map a ramp to its newest value.
  sp = filters.causal_filter("spline", window_length=8, lam=0.05)
  ramp = 0.3 + 0.7 * np.arange(8)[::-1]  # newest first
  assert np.sum(sp.b) == pytest.approx(1.0)
  assert np.dot(sp.b, ramp) == pytest.approx(ramp[0])
  with pytest.raises(ValueError, match="unknown causal filter 'kalman'"):
    filters.causal_filter("kalman")
  with pytest.raises(ValueError, match="unknown parameters"):
    filters.causal_filter("savgol", cutoff_hz=2.0)
  with pytest.raises(ValueError, match="cutoff_hz=5.0 must lie in"):
    filters.causal_filter("butterworth", cutoff_hz=5.0)


def _chunks(num=12, L=10, A=2, seed=1):
  return np.random.default_rng(seed).normal(size=(num, L, A)).astype(np.float32)


def test_post_filter_executor_runs_the_recursion_under_jit_and_vmap():
  import jax

  from cfjax import chunking

  spec = chunking.ChunkSpec(10, 8, 0)
  chunks = _chunks()
  latest = chunking.make_executor("latest", spec)
  x = np.asarray(chunking.execute_chunks(latest, chunks, 20))
  # FIR (x_t + x_{t-1}) / 2 with y_0 = x_0.
  avg = chunking.make_executor("latest", spec, post_filter=chunking.LinearFilter("ma", (0.5, 0.5)))
  run = jax.jit(chunking.execute_chunks, static_argnums=(0, 2))
  y = np.asarray(run(avg, chunks, 20))
  want = np.concatenate([x[:1], 0.5 * (x[1:] + x[:-1])])
  np.testing.assert_allclose(y, want, rtol=1e-6, atol=1e-6)
  # IIR y_t = 0.5 x_t + 0.5 y_{t-1} is the EMA executor at alpha = 0.5.
  iir = chunking.make_executor(
    "latest", spec, post_filter=chunking.LinearFilter("ema", (0.5,), (-0.5,))
  )
  ema = chunking.make_executor("ema", spec, alpha=0.5)
  batched = jax.vmap(lambda c: chunking.execute_chunks(iir, c, 20))(np.stack([chunks, -chunks]))
  np.testing.assert_allclose(
    batched[0], chunking.execute_chunks(ema, chunks, 20), rtol=1e-6, atol=1e-6
  )
  np.testing.assert_allclose(batched[1], -batched[0], rtol=1e-6, atol=1e-6)
  assert avg.config()["post_filter"] == "ma"
  with pytest.raises(ValueError, match="post_filter must be a cfjax.chunking.LinearFilter"):
    chunking.make_executor("blend", spec, post_filter="savgol")
  with pytest.raises(ValueError, match="unknown options"):
    chunking.make_executor("ema", spec, post_filter=filters.causal_filter("savgol"))
