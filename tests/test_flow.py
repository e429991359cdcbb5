"""cfjax.flow against hand-derived values: the path, the loss, Euler integration of fields whose
solution is known, RTC's mask, weight and guidance, BID's selection; under jit and vmap."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cfjax import flow


def _chunks(key, shape=(3, 5, 2)):
  k1, k2 = jax.random.split(key)
  return jax.random.normal(k1, shape), jax.random.normal(k2, shape)


def test_path_loss_and_clean_estimate_by_hand():
  noise, chunk = _chunks(jax.random.PRNGKey(0))
  t = jnp.array([0.0, 0.25, 1.0])
  x_t = flow.interpolate(noise, chunk, t)
  np.testing.assert_allclose(x_t[0], noise[0], rtol=1e-6)
  np.testing.assert_allclose(x_t[1], 0.75 * noise[1] + 0.25 * chunk[1], rtol=1e-6)
  np.testing.assert_allclose(x_t[2], chunk[2], rtol=1e-6)
  # The exact velocity has zero loss and its clean estimate is the chunk at every t.
  v = flow.velocity_target(noise, chunk)
  assert float(flow.flow_matching_loss(v, noise, chunk)) == 0.0
  np.testing.assert_allclose(flow.clean_estimate(x_t, v, t), chunk, rtol=1e-5, atol=1e-6)
  # An error of 1 on every entry of position 0 of chunk 0 only: loss = 2 entries / (3·5·2).
  wrong = v.at[0, 0].add(1.0)
  assert float(flow.flow_matching_loss(wrong, noise, chunk)) == pytest.approx(2 / 30)
  # With position 0 of chunk 0 masked out the error is not counted; the count is 14 positions.
  mask = jnp.ones((3, 5)).at[0, 0].set(0.0)
  assert float(flow.flow_matching_loss(wrong, noise, chunk, mask)) == 0.0
  wrong2 = v.at[1, 2, 1].add(2.0)
  assert float(flow.flow_matching_loss(wrong2, noise, chunk, mask)) == pytest.approx(4 / 28)
  # Per-position times (training-time RTC): the frozen prefix sits at the chunk.
  times = flow.prefix_times(jnp.array([0.1, 0.5, 0.9]), 5, jnp.array([0, 2, 5]))
  np.testing.assert_allclose(times[1], [1, 1, 0.5, 0.5, 0.5])
  np.testing.assert_allclose(times[2], np.ones(5))
  x_pos = flow.interpolate(noise, chunk, times)
  np.testing.assert_allclose(x_pos[1, :2], chunk[1, :2], rtol=1e-6)


def test_training_times_follow_their_distribution_by_hand():
  """uniform: mean 1/2, P(t < 1/2) = 1/2. π0's beta: t = s (1 - u), u ~ Beta(1.5, 1), s = 0.999,
  so t <= s, E[t] = s / 2.5 and P(t < 1/2) = 1 - (1 - 1/(2 s))^1.5 (0.6468); under jit."""
  n = 200_000
  draw = jax.jit(flow.sample_times, static_argnums=(1, 2))
  uniform = np.asarray(draw(jax.random.PRNGKey(0), n, "uniform"))
  assert uniform.shape == (n,) and 0 <= uniform.min() and uniform.max() < 1
  assert uniform.mean() == pytest.approx(0.5, abs=3e-3)
  beta = np.asarray(draw(jax.random.PRNGKey(0), n, "beta"))
  s = flow.BETA_TIME[1]
  assert 0 <= beta.min() and beta.max() <= s
  assert beta.mean() == pytest.approx(s / 2.5, abs=3e-3)
  assert (beta < 0.5).mean() == pytest.approx(1 - (1 - 0.5 / s) ** 1.5, abs=3e-3)
  # The density at the noisy end is (a / s) = 1.5 / 0.999: 1.5x the uniform's.
  assert (beta < 0.05).mean() == pytest.approx(1 - (1 - 0.05 / s) ** 1.5, abs=2e-3)
  with pytest.raises(ValueError, match=r"one of \('uniform', 'beta'\), got 'normal'"):
    flow.sample_times(jax.random.PRNGKey(0), 4, "normal")
  # A zero share q: each time is 0 with probability q, the others keep their distribution
  # (uniform: the nonzero ones have mean 1/2); q = 0 gives the plain times.
  mixed = np.asarray(
    jax.jit(flow.sample_times, static_argnums=(1, 2, 3, 4))(
      jax.random.PRNGKey(0), n, "uniform", jnp.float32, 0.25
    )
  )
  assert (mixed == 0).mean() == pytest.approx(0.25, abs=3e-3)
  assert mixed[mixed > 0].mean() == pytest.approx(0.5, abs=3e-3)
  np.testing.assert_array_equal(mixed[mixed > 0], uniform[mixed > 0])
  plain = flow.sample_times(jax.random.PRNGKey(0), n, "uniform", zero_share=0.0)
  np.testing.assert_array_equal(plain, uniform)
  with pytest.raises(ValueError, match=r"zero_share must be in \[0, 1\), got 1.0"):
    flow.sample_times(jax.random.PRNGKey(0), 4, "uniform", zero_share=1.0)


def test_euler_integrates_a_constant_and_the_straight_path_field_exactly():
  noise, target = _chunks(jax.random.PRNGKey(1))
  shift = jnp.full(noise.shape, 0.3)
  out = jax.jit(lambda x: flow.euler_sample(lambda x, t: shift, x, 10))(noise)
  np.testing.assert_allclose(out, noise + 0.3, rtol=1e-5, atol=1e-6)
  # v(x, t) = (c - x) / (1 - t): each Euler step covers 1/K of the initial gap, so K steps land
  # on c exactly (the field is only evaluated at t <= 1 - 1/K).
  for k in (1, 3, 10):
    field = lambda x, t: (target - x) / (1.0 - t[:, None, None])  # noqa: E731
    np.testing.assert_allclose(flow.euler_sample(field, noise, k), target, rtol=1e-5, atol=1e-5)
  # A clean-chunk head's field (c - x)/(1 - t) is the same: flow.velocity_of_clean; it stays
  # finite where t = 1 (a position given clean) and points at c there.
  field = lambda x, t: flow.velocity_of_clean(x, target, t)  # noqa: E731
  np.testing.assert_allclose(flow.euler_sample(field, noise, 7), target, rtol=1e-5, atol=1e-5)
  at_one = flow.velocity_of_clean(noise, target, jnp.ones(noise.shape[:2]))
  np.testing.assert_allclose(at_one, (target - noise) / flow.MIN_REMAINING_TIME, rtol=1e-5)
  # A field linear in t, v = 2t·a: x_1 = x_0 + a·Σ_k 2 (k/K) / K = x_0 + a (K - 1)/K.
  a = jnp.ones(noise.shape)
  out = flow.euler_sample(lambda x, t: 2 * t[:, None, None] * a, noise, 4)
  np.testing.assert_allclose(out, noise + 0.75, rtol=1e-5)
  # vmapped over an outer batch it equals the batch.
  batched = jax.vmap(lambda x: flow.euler_sample(lambda y, t: jnp.full(y.shape, 0.3), x, 5))(
    noise[:, None]
  )
  np.testing.assert_allclose(batched[:, 0], noise + 0.3, rtol=1e-5, atol=1e-6)
  with pytest.raises(ValueError, match="num_steps must be an int >= 1, got 0"):
    flow.euler_sample(lambda x, t: x, noise, 0)


def test_prefix_weights_are_rtc_s_soft_mask():
  lin = flow.prefix_weights(10, 2, 6, "linear")
  np.testing.assert_allclose(lin, [1, 1, 4 / 5, 3 / 5, 2 / 5, 1 / 5, 0, 0, 0, 0], rtol=1e-6)
  ex = flow.prefix_weights(10, 2, 6, "exp")
  c = np.array([4, 3, 2, 1]) / 5
  np.testing.assert_allclose(ex[2:6], c * np.expm1(c) / (math.e - 1), rtol=1e-6)
  np.testing.assert_allclose(ex[:2], [1, 1])
  np.testing.assert_allclose(ex[6:], 0)
  # d = 0: nothing frozen, the overlap still guided; d = O: only the frozen prefix.
  np.testing.assert_allclose(flow.prefix_weights(4, 0, 2, "linear"), [2 / 3, 1 / 3, 0, 0])
  np.testing.assert_allclose(flow.prefix_weights(4, 2, 2, "linear"), [1, 1, 0, 0])
  with pytest.raises(ValueError, match="0 <= d <= O <= L, got d=3, O=2, L=4"):
    flow.prefix_weights(4, 3, 2)
  with pytest.raises(ValueError, match="schedule must be one of"):
    flow.prefix_weights(4, 1, 2, "cosine")


def test_guidance_weight_by_hand():
  # t = 0.5: (0.5/0.5) · (0.25 + 0.25)/0.25 = 2; t = 0.8: 0.25 · 0.68/0.04 = 4.25; t = 0.05:
  # (0.0025 + 0.9025)/(0.05 · 0.95) = 19.05, clipped to 5; the ends take the clip.
  w = flow.guidance_weight(jnp.array([0.0, 0.05, 0.5, 0.8, 1.0]), 5.0)
  np.testing.assert_allclose(w, [5.0, 5.0, 2.0, 4.25, 5.0], rtol=1e-5)
  assert float(flow.guidance_weight(jnp.array(0.05), 100.0)) == pytest.approx(0.905 / 0.0475)
  assert float(flow.guidance_weight(jnp.array(0.8), 3.0)) == pytest.approx(3.0)


def _gaussian_field(base, s2):
  """The exact velocity for chunks ~ N(base, s2·I): the posterior mean given x_t is
  ``base + g (x_t - t·base)`` with ``g = t s2 / (t² s2 + (1 - t)²)``, and ``v = (ĉ - x_t)/(1 - t)``.
  Its clean estimate depends on x_t (J = g·I), so guidance can move it."""

  def field(x, t):
    tt = t[:, None, None]
    gain = tt * s2 / (tt**2 * s2 + (1.0 - tt) ** 2)
    estimate = base + gain * (x - tt * base)
    return (estimate - x) / (1.0 - tt)

  return field


def test_guidance_pulls_the_prefix_toward_the_target_monotonically_in_the_weight():
  # Unguided (β = 0) the sample is a draw of N(base, 0.25); guided toward target = base + 1 on
  # the prefix, the prefix ends closer to the target the larger the clip β, and the future
  # positions (W = 0) equal the unguided sample's (J is diagonal per entry).
  noise, base = _chunks(jax.random.PRNGKey(2), (2, 6, 3))
  field = _gaussian_field(base, 0.25)
  target = base + 1.0
  weights = flow.prefix_weights(6, 2, 4, "linear")
  outs, errors = [], []
  for beta in (0.0, 0.5, 2.0, 10.0):
    out = jax.jit(lambda n, b=beta: flow.rtc_sample(field, n, target, weights, 10, b))(noise)
    outs.append(out)
    errors.append(float(jnp.mean(jnp.abs(out[:, :2] - target[:, :2]))))
    np.testing.assert_allclose(out[:, 4:], outs[0][:, 4:], rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(outs[0], flow.euler_sample(field, noise, 10), rtol=1e-6, atol=1e-6)
  assert errors[0] > errors[1] > errors[2] > errors[3]
  # One guided velocity by hand: a model with v = 0 has estimate x (J = I), so the guided
  # velocity is g(t) W ⊙ (target - x), g(0.5) = 2.
  t = jnp.full((2,), 0.5)
  guided = flow.guided_velocity(lambda y, s: jnp.zeros_like(y), noise, t, target, weights, 5.0)
  np.testing.assert_allclose(guided, 2.0 * weights[None, :, None] * (target - noise), rtol=1e-5)


def test_bid_picks_the_sample_minimising_its_criterion():
  prev = jnp.zeros((2, 4, 1))
  weights = jnp.array([1.0, 1.0, 0.5, 0.0])
  offsets = jnp.array([3.0, 0.5, -1.0, 2.0])  # per sample, the same on each position
  samples = offsets[:, None, None, None] * jnp.ones((4, 2, 4, 1))
  coherence = flow.backward_coherence(samples, prev, weights)
  np.testing.assert_allclose(coherence[:, 0], 2.5 * jnp.abs(offsets))
  chunk, index = jax.jit(flow.bid_select)(samples, prev, weights)
  np.testing.assert_array_equal(index, [1, 1])
  np.testing.assert_allclose(chunk, samples[1])
  # With a weak policy whose samples sit at +0.5 as well, forward contrast repels sample 1 (it
  # is as close to the weak policy's mode as to the strong one's) and favours -1.0.
  weak = 0.5 * jnp.ones((4, 2, 4, 1))
  _, index = flow.bid_select(samples, prev, weights, weak, num_references=1)
  # Hand: positives = sample 1 (0.5), negatives = a weak 0.5; contrast = 4|s-0.5| - 4|s-0.5|
  # = 0 for every s, so the backward term decides: still sample 1.
  np.testing.assert_array_equal(index, [1, 1])
  weak = -1.0 * jnp.ones((4, 2, 4, 1))
  _, index = flow.bid_select(samples, prev, weights, weak, num_references=1)
  # negatives at -1: contrast(s) = 4|s - 0.5| - 4|s + 1|: s=3: 10-16=-6, 0.5: 0-6=-6, -1: 6-0=6,
  # 2: 6-12=-6; score = 2.5|s| + contrast: 1.5, -4.75, 8.5, -1 -> sample 1.
  np.testing.assert_array_equal(index, [1, 1])
  weak = 3.0 * jnp.ones((4, 2, 4, 1))
  _, index = flow.bid_select(samples, prev, weights, weak, num_references=1)
  # negatives at 3: contrast = 4|s-0.5| - 4|s-3|: 3: 10, 0.5: -10, -1: -10, 2: 2;
  # score: 17.5, -8.75, -7.5, 7 -> sample 1; vmapped over a leading axis the same.
  np.testing.assert_array_equal(index, [1, 1])
  vm = jax.vmap(lambda s: flow.bid_select(s, prev, weights)[1])(jnp.stack([samples, samples]))
  np.testing.assert_array_equal(vm, [[1, 1], [1, 1]])
  with pytest.raises(ValueError, match="num_references must be in \\[1, 4\\], got 0"):
    flow.bid_select(samples, prev, weights, weak)


def test_prefix_sample_holds_the_given_prefix_and_integrates_the_rest():
  noise, target = _chunks(jax.random.PRNGKey(1))
  prefix = target + 5.0
  B, L = noise.shape[:2]
  d = jnp.array([0, 2, L - 1])

  def field(x, t):  # the straight path toward target, at per-position times
    assert t.shape == (B, L)
    return flow.velocity_of_clean(x, target, t)

  out = jax.jit(lambda n: flow.prefix_sample(field, n, prefix, d, 5))(noise)
  for b in range(B):
    k = int(d[b])
    np.testing.assert_allclose(out[b, :k], prefix[b, :k], rtol=1e-6)
    np.testing.assert_allclose(out[b, k:], target[b, k:], rtol=1e-5, atol=1e-5)
