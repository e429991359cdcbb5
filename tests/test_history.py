"""Tests of cfjax.history: history corruption (paper Eq. history_dropout) and the α schedule."""

import cfjax  # noqa: F401  (XLA flags before jax)
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from absl.testing import parameterized

from cfjax import history

P, A = 4, 3
# Clean history with the first entry padding (episode start); padding carries garbage that
# must never come out.
HIST = np.array([[9.0, 9.0, 9.0], [1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]], np.float32)
VALID = np.array([0.0, 1.0, 1.0, 1.0], np.float32)
PRED = np.array(
  [[5.0, 5.0, 5.0], [-1.0, -2.0, -3.0], [-4.0, -5.0, -6.0], [0.5, 0.5, 0.5]], np.float32
)
PRED_VALID = np.array([1.0, 1.0, 0.0, 1.0], np.float32)  # step 2 not covered by the last chunk
CLEAN = HIST * VALID[:, None]


# One compiled batch function shared by the batch tests (rates traced, so it compiles once).
_BATCH = jax.jit(
  lambda k, h, v, q, sigma, alpha: history.corrupt_history_batch(
    k, h, v, q=q, sigma=sigma, alpha=alpha
  )
)
B_BIG = 4096


def _corrupt(q, sigma, alpha):
  return lambda k, h, v, p, pv: history.corrupt_history(
    k, h, v, p, pv, q=q, sigma=sigma, alpha=alpha
  )


class CorruptHistoryTest(chex.TestCase):
  @chex.variants(with_jit=True, without_jit=True)
  def test_identity_when_no_corruption(self):
    out = self.variant(_corrupt(0.0, 0.0, 0.0))(jax.random.key(0), HIST, VALID, PRED, PRED_VALID)
    np.testing.assert_array_equal(out, CLEAN)
    out = self.variant(
      lambda k, h, v: history.corrupt_history(k, h, v, q=0.0, sigma=0.0, alpha=1.0)
    )(jax.random.key(0), HIST, VALID)  # no prediction: α has nothing to mix in
    np.testing.assert_array_equal(out, CLEAN)

  @chex.variants(with_jit=True, without_jit=True)
  def test_q_one_gives_zeros(self):
    out = self.variant(_corrupt(1.0, 0.7, 0.0))(jax.random.key(1), HIST, VALID, PRED, PRED_VALID)
    np.testing.assert_array_equal(out, np.zeros((P, A)))
    # Dropped entries are still mixed with the prediction: (1 - α)·0 + α·â where covered.
    out = self.variant(_corrupt(1.0, 0.7, 0.5))(jax.random.key(1), HIST, VALID, PRED, PRED_VALID)
    np.testing.assert_allclose(out, 0.5 * PRED * (VALID * PRED_VALID)[:, None])

  @chex.variants(with_jit=True, without_jit=True)
  def test_alpha_one_gives_prediction_where_covered(self):
    out = self.variant(_corrupt(0.0, 0.0, 1.0))(jax.random.key(2), HIST, VALID, PRED, PRED_VALID)
    # row 0 padding -> 0 ; rows 1, 3 covered -> prediction ; row 2 uncovered -> clean history
    np.testing.assert_array_equal(out, np.stack([np.zeros(A), PRED[1], HIST[2], PRED[3]]))
    # α = 0.25 mixes linearly: row 1 = 0.75·[1,2,3] + 0.25·[-1,-2,-3] = [0.5, 1, 1.5]
    out = self.variant(_corrupt(0.0, 0.0, 0.25))(jax.random.key(2), HIST, VALID, PRED, PRED_VALID)
    np.testing.assert_allclose(out[1], [0.5, 1.0, 1.5], rtol=1e-6)
    np.testing.assert_allclose(out[2], HIST[2], rtol=1e-6)

  @chex.variants(with_jit=True, without_jit=True)
  def test_padding_stays_exactly_zero(self):
    valid = np.array([0.0, 0.0, 1.0, 0.0], np.float32)
    fn = self.variant(_corrupt(0.3, 0.5, 0.6))
    for seed in range(3):
      out = fn(jax.random.key(seed), HIST, valid, PRED, PRED_VALID)
      np.testing.assert_array_equal(np.asarray(out)[valid == 0], 0.0)

  def test_prediction_is_stop_gradiented(self):
    g = jax.jit(
      jax.grad(
        lambda p: jnp.sum(
          history.corrupt_history(
            jax.random.key(0), HIST, VALID, p, PRED_VALID, q=0.0, sigma=0.0, alpha=0.5
          )
        )
      )
    )(PRED)
    np.testing.assert_array_equal(g, 0.0)

  def test_traced_rates(self):
    fn = jax.jit(
      lambda k, a: history.corrupt_history(k, HIST, VALID, PRED, None, q=0.0, sigma=0.0, alpha=a)
    )
    # prediction_valid None with a prediction: every step covered.
    out = fn(jax.random.key(0), jnp.float32(1.0))
    np.testing.assert_array_equal(out, PRED * VALID[:, None])

  def test_batch_uses_one_key_per_example(self):
    hist = np.broadcast_to(HIST, (B_BIG, P, A))
    valid = np.broadcast_to(VALID, (B_BIG, P))
    key = jax.random.key(7)
    out = _BATCH(key, hist, valid, 0.3, 0.5, 0.0)
    chex.assert_shape(out, (B_BIG, P, A))
    # Same as calling the per-example function with the split keys.
    keys = jax.random.split(key, B_BIG)
    one = jax.jit(lambda k: history.corrupt_history(k, HIST, VALID, q=0.3, sigma=0.5, alpha=0.0))
    for i in range(3):
      np.testing.assert_allclose(out[i], one(keys[i]), rtol=1e-6)
    assert not np.allclose(out[0], out[1])  # examples get independent corruption

  def test_noise_and_drop_statistics(self):
    # Big batch: drop rate ≈ q, surviving entries ≈ N(ā, σ²); whole action vectors drop.
    q, sigma = 0.3, 0.5
    hist = np.ones((B_BIG, P, A), np.float32)
    out = np.asarray(
      _BATCH(jax.random.key(3), hist, np.ones((B_BIG, P), np.float32), q, sigma, 0.0)
    )
    dropped = np.all(out == 0.0, axis=-1)  # [B, P]
    assert np.array_equal(np.any(out == 0.0, axis=-1), dropped)  # all dims drop together
    # std of the drop-rate estimate: sqrt(0.3·0.7 / 16384) ≈ 0.0036; tolerance 0.02
    assert abs(dropped.mean() - q) < 0.02
    kept = out[~dropped]
    assert abs(kept.mean() - 1.0) < 0.02  # std of the mean ≈ 0.5 / sqrt(34000) ≈ 0.003
    assert abs(kept.std() - sigma) < 0.02
    # Drops are independent across history positions: P(both 0 and 1 dropped) ≈ q²
    assert abs(np.mean(dropped[:, 0] & dropped[:, 1]) - q * q) < 0.02

  def test_shape_and_value_errors(self):
    key = jax.random.key(0)
    with pytest.raises(ValueError, match="valid must be"):
      history.corrupt_history(key, HIST, VALID[:3], q=0.1, sigma=0.1, alpha=0.0)
    with pytest.raises(ValueError, match="prediction must be"):
      history.corrupt_history(key, HIST, VALID, PRED[:, :2], q=0.1, sigma=0.1, alpha=0.0)
    with pytest.raises(ValueError, match="prediction_valid must be"):
      history.corrupt_history(key, HIST, VALID, PRED, PRED_VALID[:2], q=0.1, sigma=0.1, alpha=0.0)
    with pytest.raises(ValueError, match="without prediction"):
      history.corrupt_history(key, HIST, VALID, None, PRED_VALID, q=0.1, sigma=0.1, alpha=0.0)
    with pytest.raises(ValueError, match="history must be"):
      history.corrupt_history_batch(key, HIST, VALID, q=0.1, sigma=0.1, alpha=0.0)
    with pytest.raises(ValueError, match="q must be"):
      history.corrupt_history(key, HIST, VALID, q=1.5, sigma=0.1, alpha=0.0)
    with pytest.raises(ValueError, match="sigma"):
      history.corrupt_history(key, HIST, VALID, q=0.1, sigma=-0.1, alpha=0.0)
    with pytest.raises(ValueError, match="alpha"):
      history.corrupt_history(key, HIST, VALID, q=0.1, sigma=0.1, alpha=-0.5)


class AlphaScheduleTest(chex.TestCase):
  @chex.variants(with_jit=True, without_jit=True)
  @parameterized.parameters(
    # warm-up 10, ramp 20, α_max 0.5: α = 0.5 · clip((step - 10) / 20, 0, 1)
    (0, 0.0),
    (9, 0.0),
    (10, 0.0),
    (15, 0.125),
    (20, 0.25),
    (30, 0.5),
    (1000, 0.5),
  )
  def test_values(self, step, expected):
    fn = self.variant(
      lambda s: history.alpha_schedule(s, warmup_steps=10, ramp_steps=20, alpha_max=0.5)
    )
    np.testing.assert_allclose(fn(jnp.int32(step)), expected, rtol=1e-6)

  def test_no_ramp_jumps_at_end_of_warmup(self):
    fn = jax.jit(
      jax.vmap(lambda s: history.alpha_schedule(s, warmup_steps=10, ramp_steps=0, alpha_max=0.3))
    )
    np.testing.assert_allclose(fn(jnp.array([0, 9, 10, 11])), [0.0, 0.0, 0.3, 0.3], rtol=1e-6)
    # No warm-up and no ramp: α_max from step 0.
    np.testing.assert_allclose(
      history.alpha_schedule(0, warmup_steps=0, ramp_steps=0, alpha_max=0.3), 0.3, rtol=1e-6
    )

  def test_config(self):
    cfg = history.HistoryConfig(q=0.2, sigma=0.1, alpha_max=0.4, warmup_steps=100, ramp_steps=100)
    hash(cfg)  # frozen and hashable: a static jit argument
    # step 150: 0.4 · (150 - 100) / 100 = 0.2
    np.testing.assert_allclose(jax.jit(cfg.alpha)(150), 0.2, rtol=1e-6)
    out = jax.jit(cfg.corrupt_batch)(jax.random.key(0), 0, HIST[None], VALID[None])
    chex.assert_shape(out, (1, P, A))
    np.testing.assert_array_equal(np.asarray(out)[0, 0], 0.0)

  @parameterized.parameters(
    dict(q=-0.1),
    dict(q=1.5),
    dict(sigma=-1.0),
    dict(alpha_max=1.2),
    dict(alpha_max=-0.1),
    dict(warmup_steps=-1),
    dict(ramp_steps=-5),
    dict(ramp_steps=1.5),
    dict(warmup_steps=True),
    dict(q="0.1"),
    dict(sigma=float("nan")),
  )
  def test_bad_config_raises(self, **kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
      history.HistoryConfig(**kwargs)

  def test_bad_schedule_args_raise(self):
    with pytest.raises(ValueError, match="ramp_steps"):
      history.alpha_schedule(0, warmup_steps=0, ramp_steps=-1, alpha_max=0.5)
    with pytest.raises(ValueError, match="alpha_max"):
      history.alpha_schedule(0, warmup_steps=0, ramp_steps=1, alpha_max=2.0)
    with pytest.raises(ValueError, match="step must be a scalar"):
      history.alpha_schedule(jnp.zeros(2), warmup_steps=0, ramp_steps=1, alpha_max=0.5)
