"""Tests of cfjax.spectra: the Welch PSD against a sine's known peak and Parseval."""

import chex
import numpy as np
import pytest

from cfjax import spectra


class PSDTest(chex.TestCase):
  def test_sine_peak_and_parseval(self):
    # A unit sine at 2 Hz sampled at 10 Hz for T = 50 steps sits on bin 10 (0.2 Hz bins);
    # the Hann window keeps its energy within bins 9..11, and ∫ PSD df = variance = 1/2.
    t = np.arange(50) / 10.0
    x = np.stack([np.sin(2 * np.pi * 2.0 * t)] * 2, -1)
    freqs, power = spectra.psd(x, control_hz=10.0)
    assert freqs[np.argmax(power)] == pytest.approx(2.0)
    np.testing.assert_allclose(np.sum(power) * (freqs[1] - freqs[0]), 0.5, rtol=1e-6)
    # Δ of a sine at f is a sine of amplitude 2 sin(π f / fs): power scales by 4 sin²(π/5).
    f1, p1, sem = spectra.psd(x[None], control_hz=10.0, order=1, nperseg=40, return_sem=True)
    _, p0 = spectra.psd(x[None, 1:], control_hz=10.0, nperseg=40)
    np.testing.assert_allclose(p1.sum(), 4 * np.sin(np.pi / 5) ** 2 * p0.sum(), rtol=0.05)
    assert sem.shape == f1.shape

  def test_bad_order(self):
    with pytest.raises(ValueError, match="order"):
      spectra.psd(np.zeros((10, 1)), order=4)
