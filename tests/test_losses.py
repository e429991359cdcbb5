"""Tests of cfjax.losses against hand-derived values (arithmetic in the comments)."""

import math

import cfjax  # noqa: F401  (XLA flags before jax)
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats
from absl.testing import parameterized

from cfjax import losses
from cfjax import rl_losses
from cfjax.chunking import ChunkSpec

# c = [[0, 0], [1, -1], [3, 0], [2, 2]]        (L = 4, A = 2)
# first differences: [1, -1], [2, 1], [-1, 2]  -> L1 norms 2, 3, 3 -> TV = 8
# second differences: c2 - 2c1 + c0 = [1, 2] -> 5 ; c3 - 2c2 + c1 = [-3, 1] -> 10 -> curv = 15
CHUNK = np.array([[0.0, 0.0], [1.0, -1.0], [3.0, 0.0], [2.0, 2.0]], np.float32)

# Seam pair, L = 4, O = 2, S = 2:
# prev = [[0, 0], [0, 0], [1, 2], [3, 4]], new = [[1, 1], [2, 2], [9, 9], [9, 9]]
# δ0 = new[0] - prev[2] = [0, -1] -> 1 ; δ1 = new[1] - prev[3] = [-1, -2] -> 5 ; Σ = 6
SPEC = ChunkSpec(L=4, O=2)
PREV = np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 2.0], [3.0, 4.0]], np.float32)
NEW = np.array([[1.0, 1.0], [2.0, 2.0], [9.0, 9.0], [9.0, 9.0]], np.float32)


class ContinuityTest(chex.TestCase):
  @chex.variants(with_jit=True, without_jit=True)
  def test_tv_and_curvature_full_mask(self):
    tv = self.variant(losses.tv_l1)(CHUNK, jnp.ones(4))
    d2 = self.variant(losses.curvature)(CHUNK, jnp.ones(4))
    np.testing.assert_allclose(tv, 8.0, rtol=1e-6)
    np.testing.assert_allclose(d2, 15.0, rtol=1e-6)

  @chex.variants(with_jit=True, without_jit=True)
  @parameterized.parameters(
    # mask [1,1,1,0]: TV keeps diffs 1, 2 -> 2 + 3 = 5; curvature keeps j = 2 -> 5.
    ([1, 1, 1, 0], 5.0, 5.0),
    # mask [1,0,1,1]: only diff j = 3 has both ends valid -> 3; no valid triple -> 0.
    ([1, 0, 1, 1], 3.0, 0.0),
    ([0, 0, 0, 0], 0.0, 0.0),
  )
  def test_mask_drops_differences_touching_padding(self, mask, tv_expected, d2_expected):
    mask = np.array(mask, np.float32)
    # Garbage at padded positions must not leak into the result.
    chunk = np.where(mask[:, None] > 0, CHUNK, 1e6).astype(np.float32)
    tv = self.variant(losses.tv_l1)(chunk, mask)
    d2 = self.variant(losses.curvature)(chunk, mask)
    np.testing.assert_allclose(tv, tv_expected, rtol=1e-6)
    np.testing.assert_allclose(d2, d2_expected, rtol=1e-6)

  @chex.variants(with_jit=True, without_jit=True)
  def test_continuity_loss_weights(self):
    # 0.5 * 8 + 0.1 * 15 = 5.5
    fn = self.variant(lambda c, m: losses.continuity_loss(c, m, 0.5, 0.1))
    loss, metrics = fn(CHUNK, jnp.ones(4, bool))
    np.testing.assert_allclose(loss, 5.5, rtol=1e-6)
    np.testing.assert_allclose(metrics["cont/tv_l1"], 8.0, rtol=1e-6)
    np.testing.assert_allclose(metrics["cont/curvature"], 15.0, rtol=1e-6)

  def test_short_chunks_have_no_differences(self):
    one = jnp.ones((1, 3))
    assert float(losses.tv_l1(one, jnp.ones(1))) == 0.0
    assert float(losses.curvature(jnp.ones((2, 3)), jnp.ones(2))) == 0.0

  def test_batch_is_mean_of_examples(self):
    chunks = jnp.stack([CHUNK, 2.0 * CHUNK])  # TV 8, 16; curvature 15, 60
    loss, metrics = jax.jit(lambda c, m: losses.continuity_loss_batch(c, m, 1.0, 1.0))(
      chunks, jnp.ones((2, 4))
    )
    # ((8 + 15) + (16 + 60)) / 2 = 49.5
    np.testing.assert_allclose(loss, 49.5, rtol=1e-6)
    np.testing.assert_allclose(metrics["cont/tv_l1"], 12.0, rtol=1e-6)

  def test_shape_errors(self):
    with pytest.raises(ValueError, match="mask must be"):
      losses.tv_l1(CHUNK, jnp.ones(3))
    with pytest.raises(ValueError, match="chunk must be"):
      losses.curvature(jnp.ones(4), jnp.ones(4))
    with pytest.raises(AssertionError):  # ShapeError is also what chex callers expect
      losses.tv_l1(CHUNK, jnp.ones(5))
    with pytest.raises(ValueError, match="lambda_tv"):
      losses.continuity_loss(CHUNK, jnp.ones(4), -1.0, 0.0)
    with pytest.raises(ValueError, match="batch"):
      losses.continuity_loss_batch(jnp.ones((2, 4, 2)), jnp.ones((3, 4)))


class SeamTest(chex.TestCase):
  @chex.variants(with_jit=True, without_jit=True)
  def test_value_and_metrics(self):
    fn = self.variant(lambda p, n, m: losses.seam_loss(p, n, SPEC, m, lambda_b=0.5))
    loss, metrics = fn(PREV, NEW, jnp.ones(4))
    np.testing.assert_allclose(metrics["seam/sq_err"], 6.0, rtol=1e-6)
    np.testing.assert_allclose(loss, 3.0, rtol=1e-6)  # 0.5 * 6
    # Bjump of the pair: (||δ0|| + ||δ1||) / 2 = (1 + √5) / 2
    np.testing.assert_allclose(metrics["seam/jump_l2"], (1 + math.sqrt(5)) / 2, rtol=1e-6)

  def test_mask_and_default_mask(self):
    # mask [1, 0, 1, 1] over the new chunk: only δ0 counts -> 1
    sq = losses.seam_sq_error(PREV, NEW, SPEC, jnp.array([1.0, 0.0, 1.0, 1.0]))
    np.testing.assert_allclose(sq, 1.0)
    np.testing.assert_allclose(losses.seam_sq_error(PREV, NEW, SPEC), 6.0)
    np.testing.assert_allclose(losses.seam_sq_error(PREV, NEW, SPEC, jnp.zeros(4)), 0.0)
    # Positions j >= O never count, whatever their mask or values.
    new_tail_changed = np.concatenate([NEW[:2], np.full((2, 2), -7.0, np.float32)])
    np.testing.assert_allclose(losses.seam_sq_error(PREV, new_tail_changed, SPEC, jnp.ones(4)), 6.0)

  def test_no_overlap_is_zero(self):
    loss, metrics = losses.seam_loss(PREV, NEW, ChunkSpec(L=4, O=0), jnp.ones(4))
    assert float(loss) == 0.0 and float(metrics["seam/jump_l2"]) == 0.0

  @chex.variants(with_jit=True, without_jit=True)
  def test_gradients_stop_gradient_default(self):
    fn = self.variant(
      jax.grad(
        lambda p, n: losses.seam_loss(p, n, SPEC, jnp.ones(4), lambda_b=0.5)[0], argnums=(0, 1)
      )
    )
    g_prev, g_new = fn(PREV, NEW)
    # d/dnew[j] = 2 λ δj = δj for j < O, 0 beyond; the old chunk gets nothing.
    np.testing.assert_allclose(g_new, [[0, -1], [-1, -2], [0, 0], [0, 0]], atol=1e-6)
    np.testing.assert_allclose(g_prev, np.zeros((4, 2)), atol=0)

  @chex.variants(with_jit=True, without_jit=True)
  def test_gradients_both_sides(self):
    fn = self.variant(
      jax.grad(
        lambda p, n: losses.seam_loss(
          p, n, SPEC, jnp.ones(4), lambda_b=0.5, stop_gradient_prev=False
        )[0],
        argnums=(0, 1),
      )
    )
    g_prev, g_new = fn(PREV, NEW)
    np.testing.assert_allclose(g_new, [[0, -1], [-1, -2], [0, 0], [0, 0]], atol=1e-6)
    # d/dprev[j+S] = -2 λ δj
    np.testing.assert_allclose(g_prev, [[0, 0], [0, 0], [0, 1], [1, 2]], atol=1e-6)

  def test_vmap_batch_matches_examples(self):
    prev = jnp.stack([PREV, PREV])
    new = jnp.stack([NEW, PREV])  # second pair: δ = prev[:2] - prev[2:] -> 1+4 + 9+16 = 30
    loss, _ = losses.seam_loss_batch(prev, new, SPEC, lambda_b=1.0)
    np.testing.assert_allclose(loss, (6.0 + 30.0) / 2, rtol=1e-6)

  def test_errors(self):
    with pytest.raises(ValueError, match="L=4"):
      losses.seam_sq_error(jnp.ones((5, 2)), jnp.ones((5, 2)), SPEC, jnp.ones(5))
    with pytest.raises(ValueError):
      losses.seam_sq_error(jnp.ones((4, 3)), jnp.ones((4, 2)), SPEC)
    with pytest.raises(ValueError, match="ChunkSpec"):
      losses.seam_loss(PREV, NEW, (4, 2))
    with pytest.raises(ValueError, match="lambda_b"):
      losses.seam_loss(PREV, NEW, SPEC, lambda_b=-0.1)


class GaussianTest(chex.TestCase):
  @chex.variants(with_jit=True, without_jit=True)
  def test_nll_matches_scipy(self):
    rng = np.random.default_rng(0)
    mean, target = rng.normal(size=(2, 5, 3)).astype(np.float32)
    log_std = rng.uniform(-1.0, 0.5, size=(5, 3)).astype(np.float32)
    mask = np.array([1, 1, 1, 0, 0], np.float32)
    logpdf = scipy.stats.norm.logpdf(target, loc=mean, scale=np.exp(log_std))
    nll = self.variant(losses.gaussian_nll)(mean, log_std, target, mask)
    np.testing.assert_allclose(nll, -logpdf[:3].sum(), rtol=1e-5)
    per_step = self.variant(losses.gaussian_log_prob)(mean, log_std, target)
    np.testing.assert_allclose(per_step, logpdf.sum(-1), rtol=1e-5)

  @chex.variants(with_jit=True, without_jit=True)
  def test_bc_loss_kinds(self):
    # mean 0, target [[1, 2], [3, 4]], mask [1, 0]: squared error 1 + 4 = 5, per entry 2.5
    mean = jnp.zeros((2, 2))
    target = jnp.array([[1.0, 2.0], [3.0, 4.0]])
    mask = jnp.array([1.0, 0.0])
    loss, metrics = self.variant(lambda *a: losses.bc_loss(*a, kind="mse"))(
      mean, jnp.zeros((2, 2)), target, mask
    )
    np.testing.assert_allclose(loss, 5.0)
    np.testing.assert_allclose(metrics["bc/mse_per_entry"], 2.5)
    # NLL with σ = 1: 0.5 * 5 + 2 * 0.5 log(2π)
    loss, _ = self.variant(lambda *a: losses.bc_loss(*a, kind="nll"))(
      mean, jnp.zeros((2, 2)), target, mask
    )
    np.testing.assert_allclose(loss, 2.5 + math.log(2 * math.pi), rtol=1e-6)

  @chex.variants(with_jit=True, without_jit=True)
  def test_beta_nll_value_and_gradients_by_hand(self):
    # One valid entry: mean 0.5, target 1.5, σ = 2 (z = -0.5); a padded step is ignored.
    # β = 0.5: weight sg(σ^(2β)) = 2; value 2 (z²/2 + log 2 + ½ log 2π);
    # ∂/∂mean = σ^(2β-2) (mean - target) = -0.5; ∂/∂log σ = σ^(2β) (1 - z²) = 1.5.
    mean = jnp.array([[0.5], [9.0]])
    log_std = jnp.full((2, 1), math.log(2.0))
    target = jnp.array([[1.5], [0.0]])
    mask = jnp.array([1.0, 0.0])

    def loss(m, s, beta):
      return losses.bc_loss(m, s, target, mask, kind="beta_nll", beta=beta)[0]

    value, (g_mean, g_log_std) = self.variant(
      jax.value_and_grad(loss, argnums=(0, 1)), static_argnums=2
    )(mean, log_std, 0.5)
    nll = 0.125 + math.log(2.0) + 0.5 * math.log(2 * math.pi)
    np.testing.assert_allclose(value, 2.0 * nll, rtol=1e-6)
    np.testing.assert_allclose(g_mean, [[-0.5], [0.0]], rtol=1e-6)
    np.testing.assert_allclose(g_log_std, [[1.5], [0.0]], rtol=1e-6)
    # β = 1: the mean's gradient is the squared error's, halved (mean - target = -1);
    # ∂/∂log σ = σ² (1 - z²) = 3.
    _, (g_mean, g_log_std) = jax.value_and_grad(loss, argnums=(0, 1))(mean, log_std, 1.0)
    np.testing.assert_allclose(g_mean, [[-1.0], [0.0]], rtol=1e-6)
    np.testing.assert_allclose(g_log_std, [[3.0], [0.0]], rtol=1e-6)
    # β = 0 is the NLL, value and gradient.
    nll_grad = jax.grad(lambda m: losses.gaussian_nll(m, log_std, target, mask))(mean)
    np.testing.assert_allclose(loss(mean, log_std, 0.0), nll, rtol=1e-6)
    np.testing.assert_allclose(jax.grad(loss)(mean, log_std, 0.0), nll_grad, rtol=1e-6)
    with pytest.raises(ValueError, match="beta"):
      losses.beta_gaussian_nll(mean, log_std, target, mask, 1.5)
    with pytest.raises(ValueError, match="bc_beta"):
      losses.SupervisedLossConfig(bc_kind="beta_nll", bc_beta=-0.1)

  def test_bc_batch_and_mse_ignores_log_std(self):
    mean = jnp.zeros((3, 2, 2))
    target = jnp.ones((3, 2, 2))
    mask = jnp.array([[1.0, 1.0], [1.0, 0.0], [0.0, 0.0]])  # squared errors 4, 2, 0
    loss_fn = lambda s: losses.bc_loss_batch(mean, s, target, mask, kind="mse")[0]
    loss, g = jax.jit(jax.value_and_grad(loss_fn))(jnp.zeros_like(mean))
    np.testing.assert_allclose(loss, 2.0)
    np.testing.assert_array_equal(g, 0.0)
    with pytest.raises(ValueError, match="kind"):
      losses.bc_loss(mean[0], mean[0], target[0], mask[0], kind="l1")
    with pytest.raises(ValueError, match="same shape"):
      losses.gaussian_nll(jnp.zeros((2, 2)), jnp.zeros((2, 3)), jnp.zeros((2, 2)), jnp.ones(2))

  @chex.variants(with_jit=True, without_jit=True)
  def test_kl_and_entropy_1d(self):
    # 1-D: μ = 1, σ = 2 vs μ_old = 0, σ_old = 1:
    # KL = log(σ_old/σ) + (σ² + (μ-μ_old)²)/(2σ_old²) - 1/2 = -log 2 + 5/2 - 1/2 = 1.3068528
    # H = ½ log(2πe) + log σ = 1.4189385 + 0.6931472 = 2.1120857
    # Second step is padding (mask 0) with garbage values.
    mean = jnp.array([[1.0], [50.0]])
    log_std = jnp.array([[math.log(2.0)], [3.0]])
    mean_old = jnp.array([[0.0], [-50.0]])
    log_std_old = jnp.zeros((2, 1))
    mask = jnp.array([1.0, 0.0])
    kl = self.variant(losses.gaussian_kl)(mean, log_std, mean_old, log_std_old, mask)
    ent = self.variant(losses.gaussian_entropy)(log_std, mask)
    np.testing.assert_allclose(kl, 2.0 - math.log(2.0), rtol=1e-6)
    np.testing.assert_allclose(ent, 0.5 * math.log(2 * math.pi * math.e) + math.log(2.0), rtol=1e-6)
    # Identical distributions: KL = 0.
    np.testing.assert_allclose(
      losses.gaussian_kl(mean, log_std, mean, log_std, jnp.ones(2)), 0.0, atol=1e-6
    )

  def test_kl_old_policy_gets_no_gradient(self):
    mean, log_std = jnp.ones((2, 1)), jnp.zeros((2, 1))
    g_mean_old, g_log_std_old = jax.grad(
      lambda mo, so: losses.gaussian_kl(mean, log_std, mo, so, jnp.ones(2)), argnums=(0, 1)
    )(jnp.zeros((2, 1)), jnp.zeros((2, 1)))
    np.testing.assert_array_equal(g_mean_old, 0.0)
    np.testing.assert_array_equal(g_log_std_old, 0.0)
    # d KL / d μ = (μ - μ_old) / σ_old² = 1 per entry
    g_mean = jax.grad(
      lambda m: losses.gaussian_kl(m, log_std, jnp.zeros((2, 1)), jnp.zeros((2, 1)), jnp.ones(2))
    )(mean)
    np.testing.assert_allclose(g_mean, 1.0)


class AWACTest(chex.TestCase):
  @chex.variants(with_jit=True, without_jit=True)
  def test_weights_clip_at_one_and_w_max(self):
    # τ = 0.5, w_max = 10: A = -3, 0 -> 1 ; 0.5 -> e ; 1 -> e² ; 5 -> e^10 clipped to 10
    adv = jnp.array([-3.0, 0.0, 0.5, 1.0, 5.0, 1e4])
    w = self.variant(lambda a: rl_losses.advantage_weights(a, temperature=0.5, w_max=10.0))(adv)
    np.testing.assert_allclose(w, [1.0, 1.0, math.e, math.e**2, 10.0, 10.0], rtol=1e-6)
    g = jax.grad(lambda a: jnp.sum(rl_losses.advantage_weights(a, temperature=0.5, w_max=10.0)))(
      adv
    )
    np.testing.assert_array_equal(g, 0.0)
    with pytest.raises(ValueError, match="temperature"):
      rl_losses.advantage_weights(adv, temperature=0.0, w_max=10.0)
    with pytest.raises(ValueError, match="w_max"):
      rl_losses.advantage_weights(adv, temperature=1.0, w_max=0.5)

  @chex.variants(with_jit=True, without_jit=True)
  def test_actor_loss_value_mask_and_stop_gradient(self):
    # L = 3, A = 1, mean 0, σ = 1, ã = [1, 2, 7], w = [2, 3, 5], executed mask [1, 1, 0]
    # log π = -a²/2 - ½ log 2π = [-1.4189385, -2.9189385, ...]
    # loss = 2 * 1.4189385 + 3 * 2.9189385 = 11.5946926
    mean = jnp.zeros((3, 1))
    actions = jnp.array([[1.0], [2.0], [7.0]])
    weights = jnp.array([2.0, 3.0, 5.0])
    mask = jnp.array([1.0, 1.0, 0.0])
    fn = self.variant(rl_losses.awac_actor_loss)
    loss, metrics = fn(mean, jnp.zeros((3, 1)), actions, weights, mask)
    c = 0.5 * math.log(2 * math.pi)
    np.testing.assert_allclose(loss, 2 * (0.5 + c) + 3 * (2 + c), rtol=1e-6)
    np.testing.assert_allclose(metrics["awac/weight_mean"], 2.5)
    g_w, g_mean = jax.grad(
      lambda w, m: rl_losses.awac_actor_loss(m, jnp.zeros((3, 1)), actions, w, mask)[0],
      argnums=(0, 1),
    )(weights, mean)
    np.testing.assert_array_equal(g_w, 0.0)
    # d loss / d μ_j = -w_j (a_j - μ_j) / σ² on executed positions: [-2, -6, 0]
    np.testing.assert_allclose(g_mean[:, 0], [-2.0, -6.0, 0.0])

  @chex.variants(with_jit=True, without_jit=True)
  def test_expectile_asymmetry(self):
    # v = 0, q = [1, -1] -> A = [1, -1]; τ_e = 0.7: ρ = [0.7, 0.3]; loss = (0.7 + 0.3) / 2
    q, v = jnp.array([1.0, -1.0]), jnp.zeros(2)
    fn = self.variant(lambda q, v, m: rl_losses.value_loss(q, v, expectile=0.7, mask=m))
    loss, _ = fn(q, v, jnp.ones(2))
    np.testing.assert_allclose(loss, 0.5, rtol=1e-6)
    loss_pos, _ = fn(q, v, jnp.array([1.0, 0.0]))
    loss_neg, _ = fn(q, v, jnp.array([0.0, 1.0]))
    np.testing.assert_allclose(loss_pos, 0.7, rtol=1e-6)
    np.testing.assert_allclose(loss_neg, 0.3, rtol=1e-6)
    # Q is a stop-gradiented target; d/dv = -2 ρ A / B = [-0.7, 0.3]
    g_q, g_v = jax.grad(lambda q, v: rl_losses.value_loss(q, v, expectile=0.7)[0], argnums=(0, 1))(
      q, v
    )
    np.testing.assert_array_equal(g_q, 0.0)
    np.testing.assert_allclose(g_v, [-0.7, 0.3], rtol=1e-6)
    # Twin heads: the min is used: min([1, -1], [3, -2]) = [1, -2] -> (0.7 + 0.3*4) / 2
    loss2, _ = rl_losses.value_loss(jnp.array([[1.0, -1.0], [3.0, -2.0]]), v, expectile=0.7)
    np.testing.assert_allclose(loss2, 0.95, rtol=1e-6)

  @chex.variants(with_jit=True, without_jit=True)
  def test_q_loss_single_and_twin(self):
    # γ = 0.5, r = [1, 0], done = [1, 0], V' = [5, 3] -> target = [1, 0 + 0.5 * 3] = [1, 1.5]
    r, done, next_v = jnp.array([1.0, 0.0]), jnp.array([1.0, 0.0]), jnp.array([5.0, 3.0])
    fn = self.variant(lambda q, r, d, nv: rl_losses.q_loss(q, r, d, nv, discount=0.5))
    # one head q = [1, 2]: errors [0, 0.5] -> mean(0, 0.25) = 0.125
    loss, metrics = fn(jnp.array([1.0, 2.0]), r, done, next_v)
    np.testing.assert_allclose(loss, 0.125, rtol=1e-6)
    np.testing.assert_allclose(metrics["critic/target_mean"], 1.25, rtol=1e-6)
    # twin q = [[1, 2], [0, 1.5]]: per head [0, .25] and [1, 0] -> summed [1, .25] -> mean .625
    loss, _ = fn(jnp.array([[1.0, 2.0], [0.0, 1.5]]), r, done, next_v)
    np.testing.assert_allclose(loss, 0.625, rtol=1e-6)
    g_q, g_nv = jax.grad(
      lambda q, nv: rl_losses.q_loss(q, r, done, nv, discount=0.5)[0], argnums=(0, 1)
    )(jnp.array([[1.0, 2.0], [0.0, 1.5]]), next_v)
    np.testing.assert_array_equal(g_nv, 0.0)  # target stop-gradiented
    # d/dq_h = 2 (q_h - target) / B = [[0, .5], [-1, 0]]
    np.testing.assert_allclose(g_q, [[0.0, 0.5], [-1.0, 0.0]], atol=1e-6)

  def test_all_zero_mask_is_zero_with_finite_grad(self):
    q = jnp.array([1.0, 2.0])
    loss, _ = rl_losses.q_loss(q, jnp.zeros(2), jnp.zeros(2), jnp.zeros(2), mask=jnp.zeros(2))
    g = jax.grad(
      lambda q: rl_losses.q_loss(q, jnp.zeros(2), jnp.zeros(2), jnp.zeros(2), mask=jnp.zeros(2))[0]
    )(q)
    assert float(loss) == 0.0
    np.testing.assert_array_equal(g, 0.0)
    g = jax.grad(lambda x: losses.masked_mean(x, jnp.zeros(3)))(jnp.ones(3))
    np.testing.assert_array_equal(g, 0.0)
    # NaN/inf garbage in padding does not leak into masked sums, means or their gradients.
    x = jnp.array([[1.0, 2.0], [jnp.nan, jnp.inf]])
    np.testing.assert_allclose(losses.masked_mean(x, jnp.array([1.0, 0.0])), 1.5)
    g = jax.grad(lambda x: losses.masked_sum(x, jnp.array([1.0, 0.0])))(x)
    np.testing.assert_array_equal(g, [[1.0, 1.0], [0.0, 0.0]])
    with pytest.raises(ValueError, match="leading part"):
      losses.masked_mean(x, jnp.ones(3))

  def test_critic_shape_errors(self):
    with pytest.raises(ValueError, match="batch size"):
      rl_losses.q_loss(jnp.ones((2, 3)), jnp.ones(2), jnp.ones(2), jnp.ones(2))
    with pytest.raises(ValueError, match="same shape"):
      rl_losses.q_loss(jnp.ones(2), jnp.ones(2), jnp.ones(3), jnp.ones(2))
    with pytest.raises(ValueError, match="mask"):
      rl_losses.value_loss(jnp.ones(2), jnp.ones(2), mask=jnp.ones(3))
    with pytest.raises(ValueError, match="expectile"):
      rl_losses.value_loss(jnp.ones(2), jnp.ones(2), expectile=1.5)
    with pytest.raises(ValueError, match="discount"):
      rl_losses.q_loss(jnp.ones(2), jnp.ones(2), jnp.ones(2), jnp.ones(2), discount=-0.1)


class CombinedTest(chex.TestCase):
  def test_supervised_loss_is_sum_of_terms(self):
    rng = np.random.default_rng(1)
    mp, sp, tp, m, s, t = rng.normal(size=(6, 4, 2)).astype(np.float32)
    mask_prev = np.ones(4, np.float32)
    mask = np.array([1, 1, 1, 0], np.float32)
    cfg = losses.SupervisedLossConfig(lambda_tv=0.1, lambda_d2=0.2, lambda_b=0.3)
    loss, metrics = jax.jit(lambda *a: losses.supervised_loss(*a, SPEC, cfg))(
      mp, sp, tp, mask_prev, m, s, t, mask
    )

    @jax.jit
    def expected_terms():
      bc = 0.5 * (losses.gaussian_nll(m, s, t, mask) + losses.gaussian_nll(mp, sp, tp, mask_prev))
      cont = 0.5 * (
        losses.continuity_loss(m, mask, 0.1, 0.2)[0]
        + losses.continuity_loss(mp, mask_prev, 0.1, 0.2)[0]
      )
      seam = 0.3 * losses.seam_sq_error(mp, m, SPEC)  # overlap j < 2 is valid in both windows
      new_only = losses.gaussian_nll(m, s, t, mask) + losses.continuity_loss(m, mask, 0.1, 0.2)[0]
      return bc, cont, seam, new_only

    bc, cont, seam, new_only = expected_terms()
    np.testing.assert_allclose(loss, bc + cont + seam, rtol=1e-5)
    np.testing.assert_allclose(metrics["sup/loss"], loss)
    # train_prev = False: only the new window's BC and continuity terms.
    cfg2 = losses.SupervisedLossConfig(lambda_tv=0.1, lambda_d2=0.2, lambda_b=0.3, train_prev=False)
    loss2, _ = jax.jit(lambda *a: losses.supervised_loss(*a, SPEC, cfg2))(
      mp, sp, tp, mask_prev, m, s, t, mask
    )
    np.testing.assert_allclose(loss2, new_only + seam, rtol=1e-5)
    # Seam validity needs the previous window valid at the same time: mask_prev [1,1,1,0]
    # invalidates prev[3] = time of new[1] -> only δ0 counts.
    _, metrics3 = jax.jit(lambda *a: losses.supervised_loss(*a, SPEC, cfg))(
      mp, sp, tp, np.array([1, 1, 1, 0], np.float32), m, s, t, np.ones(4, np.float32)
    )
    np.testing.assert_allclose(metrics3["seam/sq_err"], np.sum((m[0] - mp[2]) ** 2), rtol=1e-5)

  def test_supervised_batch_vmap_matches_loop(self):
    rng = np.random.default_rng(2)
    arrays = [rng.normal(size=(3, 4, 2)).astype(np.float32) for _ in range(6)]
    mp, sp, tp, m, s, t = arrays
    masks = np.ones((3, 4), np.float32)
    loss, _ = jax.jit(lambda *a: losses.supervised_loss_batch(*a, SPEC))(
      mp, sp, tp, masks, m, s, t, masks
    )
    one = jax.jit(lambda *a: losses.supervised_loss(*a, SPEC)[0])
    per = [one(mp[i], sp[i], tp[i], masks[i], m[i], s[i], t[i], masks[i]) for i in range(3)]
    np.testing.assert_allclose(loss, np.mean(per), rtol=1e-5)

  def test_awac_policy_loss_is_sum_of_terms(self):
    rng = np.random.default_rng(3)
    mean, log_std, actions, prev, mean_old, log_std_old = (
      rng.normal(size=(6, 4, 2)).astype(np.float32) * 0.5
    )
    adv = np.array([0.2, -0.1, 0.0, 0.3], np.float32)
    exec_mask = np.array([1, 1, 0, 0], np.float32)  # S = 2 executed positions
    chunk_mask = np.ones(4, np.float32)
    cfg = rl_losses.AWACLossConfig(
      temperature=0.5,
      w_max=20.0,
      lambda_tv=0.1,
      lambda_d2=0.2,
      lambda_b=0.3,
      beta_kl=0.4,
      lambda_h=0.05,
    )
    loss, metrics = jax.jit(lambda *a: rl_losses.awac_policy_loss(*a, SPEC, cfg))(
      mean, log_std, actions, adv, exec_mask, chunk_mask, prev, chunk_mask, mean_old, log_std_old
    )

    @jax.jit
    def expected_loss():
      w = rl_losses.advantage_weights(adv, temperature=0.5, w_max=20.0)
      return (
        rl_losses.awac_actor_loss(mean, log_std, actions, w, exec_mask)[0]
        + losses.continuity_loss(mean, chunk_mask, 0.1, 0.2)[0]
        + 0.3 * losses.seam_sq_error(prev, mean, SPEC)
        + 0.4 * losses.gaussian_kl(mean, log_std, mean_old, log_std_old, chunk_mask)
        - 0.05 * losses.gaussian_entropy(log_std, chunk_mask)
      )

    expected = expected_loss()
    np.testing.assert_allclose(loss, expected, rtol=1e-5)
    assert float(metrics["awac/weight_clip_frac"]) == 0.0
    batch = [
      np.stack([x, x])
      for x in (
        mean,
        log_std,
        actions,
        adv,
        exec_mask,
        chunk_mask,
        prev,
        chunk_mask,
        mean_old,
        log_std_old,
      )
    ]
    loss_b, _ = jax.jit(lambda *a: rl_losses.awac_policy_loss_batch(*a, SPEC, cfg))(*batch)
    np.testing.assert_allclose(loss_b, loss, rtol=1e-5)

  def test_configs_validate(self):
    with pytest.raises(ValueError, match="bc_kind"):
      losses.SupervisedLossConfig(bc_kind="huber")
    with pytest.raises(ValueError, match="lambda_b"):
      losses.SupervisedLossConfig(lambda_b=-1.0)
    with pytest.raises(ValueError, match="train_prev"):
      losses.SupervisedLossConfig(train_prev=1)
    with pytest.raises(ValueError, match="temperature"):
      rl_losses.AWACLossConfig(temperature=0.0)
    with pytest.raises(ValueError, match="w_max"):
      rl_losses.AWACLossConfig(w_max=0.9)
    with pytest.raises(ValueError, match="expectile"):
      rl_losses.AWACLossConfig(expectile=1.2)
    hash(rl_losses.AWACLossConfig())  # static-argument friendly

  def test_l1_prior(self):
    params = {
      "dense": {"kernel": jnp.array([[1.0, -2.0]]), "bias": jnp.array([3.0])},
      "log_std": {"kernel": jnp.array([-0.5])},
      "embed": {"embedding": jnp.array([[0.25]])},
      "chunk_pos": jnp.array([4.0]),
    }
    # kernels outside the log-std head: 1 + 2 = 3 ; everything: 3 + 0.5 + 0.25 + 3 + 4 = 10.75
    loss, metrics = jax.jit(lambda p: losses.l1_prior(p, 0.1))(params)
    np.testing.assert_allclose(loss, 0.3, rtol=1e-6)
    np.testing.assert_allclose(metrics["prior/num_params"], 2)
    loss_all, _ = losses.l1_prior(params, 0.1, kernels_only=False)
    np.testing.assert_allclose(loss_all, 1.075, rtol=1e-6)
    g = jax.grad(lambda p: losses.l1_prior(p, 1.0)[0])(params)
    np.testing.assert_allclose(g["dense"]["kernel"], [[1.0, -1.0]])
    np.testing.assert_array_equal(g["dense"]["bias"], 0.0)
    # The log-std head is left alone (under mse nothing else moves it).
    np.testing.assert_array_equal(g["log_std"]["kernel"], 0.0)
    with pytest.raises(ValueError, match="coef"):
      losses.l1_prior(params, -1.0)
