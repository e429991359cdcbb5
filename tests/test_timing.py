"""Tests of cfjax.timing: ARL by hand and the policy-call timer."""

import time

import chex
import jax.numpy as jnp
import numpy as np
import pytest

from cfjax import timing
from cfjax.chunking import ChunkSpec


class TimingTest(chex.TestCase):
  def test_arl_by_hand(self):
    spec = ChunkSpec(L=10, O=8)
    # Σ T = 0.05 + 0.01 + 0.01 + 0.02 = 0.09 s over 10 + 3·2 = 16 actions -> 5.625 ms.
    assert timing.arl([0.05, 0.01, 0.01, 0.02], spec) == pytest.approx(0.09 / 16)
    # Two episodes of two calls: 0.10 s over 2·(10 + 2) = 24 actions.
    assert timing.arl([[0.05, 0.01], [0.03, 0.01]], spec) == pytest.approx(0.10 / 24)
    with pytest.raises(ValueError, match="call_times_s"):
      timing.arl([], spec)
    with pytest.raises(ValueError, match=">= 0"):
      timing.arl([0.1, -0.01], spec)

  def test_time_policy_calls(self):
    def slow(x):
      time.sleep(0.01)
      return x + 1

    times = timing.time_policy_calls(slow, (jnp.ones(3),), n=3)
    assert times.shape == (3,)
    assert np.all(times >= 0.01)
    with pytest.raises(ValueError, match="n must be"):
      timing.time_policy_calls(slow, (jnp.ones(3),), n=0)
