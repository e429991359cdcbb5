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
