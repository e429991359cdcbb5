"""Tests for cfjax.networks: shapes, log-std bounds, instruction/mask handling, counts."""

import cfjax  # noqa: F401  (XLA flags before jax)
import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cfjax import networks, normalization, running_stats
from cfjax import critics as critics_lib

OBS, A, P, L, VOCAB, W, B = 7, 2, 3, 5, 6, 4, 3


def _config(trunk="mlp", **kw):
  base = dict(
    L=L,
    p=P,
    hidden_sizes=(32, 32),
    embed_size=8,
    trunk=trunk,
    transformer_dim=16,
    transformer_layers=1,
    transformer_heads=2,
  )
  base.update(kw)
  return networks.NetworkConfig(**base)


@pytest.fixture(scope="module", params=["mlp", "transformer"])
def policy_and_params(request):
  policy = networks.make_policy(_config(request.param), OBS, A, VOCAB)
  return policy, policy.init(jax.random.PRNGKey(0))


def _inputs(seed=0):
  rng = np.random.default_rng(seed)
  obs = jnp.asarray(rng.normal(size=(B, OBS)), jnp.float32)
  hist = jnp.asarray(rng.normal(size=(B, P, A)), jnp.float32)
  mask = jnp.asarray([[0, 0, 1], [0, 1, 1], [1, 1, 1]], jnp.float32)
  tokens = jnp.asarray([[1, 2, 0, 0], [3, 0, 0, 0], [4, 5, 1, 0]], jnp.int32)
  return obs, hist, mask, tokens


class TestPolicy:
  def test_shapes_and_log_std_bounds(self, policy_and_params):
    policy, params = policy_and_params
    obs, hist, mask, tokens = _inputs()
    mean, log_std = policy.apply(params, obs, hist, mask, tokens)
    chex.assert_shape([mean, log_std], (B, L, A))
    chex.assert_tree_all_finite((mean, log_std))
    # Huge inputs saturate the tanh squash: log_std must stay inside [-5, 0.5].
    _, log_std_big = policy.apply(params, 1e4 * obs, 1e4 * hist, mask, tokens)
    cfg = policy.config
    assert float(log_std_big.min()) >= cfg.log_std_min
    assert float(log_std_big.max()) <= cfg.log_std_max
    assert float(jnp.abs(log_std_big - log_std).max()) > 0  # state dependent

  def test_jit_and_vmap_agree(self, policy_and_params):
    policy, params = policy_and_params
    obs, hist, mask, tokens = _inputs()
    eager = policy.apply(params, obs, hist, mask, tokens)
    jitted = jax.jit(policy.apply)(params, obs, hist, mask, tokens)
    # vmap over single examples (each with a batch of 1) equals the batched call.
    one = lambda o, h, m, t: jax.tree.map(  # noqa: E731
      lambda x: x[0], policy.apply(params, o[None], h[None], m[None], t[None])
    )
    mapped = jax.vmap(one)(obs, hist, mask, tokens)
    for got in (jitted, mapped):
      np.testing.assert_allclose(got[0], eager[0], rtol=1e-5, atol=1e-5)
      np.testing.assert_allclose(got[1], eager[1], rtol=1e-5, atol=1e-5)

  def test_reads_instruction(self, policy_and_params):
    policy, params = policy_and_params
    obs, hist, mask, tokens = _inputs()
    mean_a, _ = policy.apply(params, obs, hist, mask, tokens)
    mean_b, _ = policy.apply(params, obs, hist, mask, (tokens % (VOCAB - 1)) + 1)
    assert float(jnp.abs(mean_a - mean_b).min(axis=(1, 2)).min()) > 0
    # Pad tokens (id 0) are ignored: extra padding leaves the output unchanged.
    padded = jnp.concatenate([tokens, jnp.zeros((B, 3), jnp.int32)], axis=1)
    mean_p, _ = policy.apply(params, obs, hist, mask, padded)
    np.testing.assert_allclose(mean_p, mean_a, rtol=1e-5, atol=1e-6)

  def test_padded_history_entries_are_ignored(self, policy_and_params):
    policy, params = policy_and_params
    obs, hist, mask, tokens = _inputs()
    mean, log_std = policy.apply(params, obs, hist, mask, tokens)
    garbage = hist + 100.0 * (1.0 - mask)[..., None]
    mean_g, log_std_g = policy.apply(params, obs, garbage, mask, tokens)
    np.testing.assert_allclose(mean_g, mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(log_std_g, log_std, rtol=1e-5, atol=1e-6)
    # ... while valid entries do matter.
    mean_v, _ = policy.apply(params, obs, hist + mask[..., None], mask, tokens)
    assert float(jnp.abs(mean_v - mean).max()) > 1e-4

  def test_rejects_wrong_shapes(self, policy_and_params):
    policy, params = policy_and_params
    obs, hist, mask, tokens = _inputs()
    with pytest.raises(AssertionError):
      policy.apply(params, obs[:, :-1], hist, mask, tokens)


def test_mlp_param_count_by_hand():
  policy = networks.make_policy(_config("mlp"), OBS, A, VOCAB)
  # embed 6*8 = 48; encoder features 7 + 3*2 + 3 + 8 = 24;
  # dense 24->32: 24*32+32 = 800; 32->32: 1056; mean and log_std heads 32->10: 330 each.
  assert networks.param_count(policy.init(jax.random.PRNGKey(0))) == 48 + 800 + 1056 + 660


def test_critics_shapes_and_counts():
  critics = critics_lib.make_critics(_config(), OBS, A, VOCAB)
  params = critics.init(jax.random.PRNGKey(1))
  obs, hist, mask, tokens = _inputs()
  action = jnp.ones((B, A))
  position = jnp.asarray([0, 1, 4], jnp.int32)
  q = jax.jit(critics.q.apply)(params["q"], obs, hist, mask, tokens, action, position)
  v = jax.jit(critics.v.apply)(params["v"], obs, hist, mask, tokens)
  chex.assert_shape(q, (B, 2))
  chex.assert_shape(v, (B,))
  assert float(jnp.abs(q[:, 0] - q[:, 1]).min()) > 0  # independent twin heads
  q_pos = critics.q.apply(params["q"], obs, hist, mask, tokens, action, position + 1)
  assert float(jnp.abs(q_pos - q).max()) > 0  # reads the in-chunk position
  # V: embed 48 + encoder->32 800 + 1056 + out 33 = 1937.
  assert networks.param_count(params["v"]) == 48 + 800 + 1056 + 33
  # Q input adds A + L = 7 features: 31 -> 32: 1024, per head 1024+1056+33 = 2113.
  assert networks.param_count(params["q"]) == 48 + 2 * 2113


def test_factories_are_hashable_and_validate():
  a = networks.make_policy(_config(), OBS, A, ("<pad>", "x", "y", "z", "u", "v"))
  b = networks.make_policy(_config(), OBS, A, VOCAB)
  assert a == b and hash(a) == hash(b)
  with pytest.raises(ValueError, match="trunk"):
    _config(trunk="lstm")
  with pytest.raises(ValueError, match="log_std_min"):
    _config(log_std_min=1.0, log_std_max=0.0)
  with pytest.raises(ValueError, match="activation"):
    _config(activation="sigmoidal")
  with pytest.raises(ValueError, match="instruction_vocab"):
    networks.make_policy(_config(), OBS, A, "abc")
  cfg = _config(trunk="transformer")
  assert networks.NetworkConfig.from_dict(cfg.to_dict()) == cfg


class RunningStatsTest(chex.TestCase):
  @chex.variants(with_jit=True, without_jit=True)
  def test_running_stats_by_hand(self):
    update = self.variant(running_stats.update_running_stats)
    stats = running_stats.init_running_stats(1)
    stats = update(stats, jnp.asarray([[1.0], [3.0]]))
    stats = update(stats, jnp.asarray([[5.0], [100.0]]), jnp.asarray([1.0, 0.0]))
    # Seen 1, 3, 5 (100 masked out): mean 3, population var (4 + 0 + 4) / 3 = 8/3.
    np.testing.assert_allclose(stats.mean, [3.0], rtol=1e-6)
    np.testing.assert_allclose(stats.std**2, [8.0 / 3.0], rtol=1e-6)
    np.testing.assert_allclose(stats.count, 3.0)
    z = self.variant(running_stats.normalize)(stats, jnp.asarray([[3.0 + np.sqrt(8.0 / 3.0)]]))
    np.testing.assert_allclose(z, [[1.0]], rtol=1e-5)
    fresh = running_stats.init_running_stats(2)
    np.testing.assert_allclose(
      running_stats.normalize(fresh, jnp.asarray([2.0, -3.0])), [2.0, -3.0]
    )


def test_normalised_action_and_history_coordinates_by_hand():
  # Action dim 0 relative to obs[1], dim 1 absolute; shift (0.5, -1), scale (2, 0.25).
  cfg = networks.NetworkConfig(
    L=3, p=2, residual_obs_index=(1, -1), action_shift=(0.5, -1.0), action_scale=(2.0, 0.25)
  )
  obs = jnp.array([[9.0, 3.0], [0.0, -1.0]])  # [B=2, O=2]
  history = jnp.array([[[4.5, -0.5], [3.5, -1.0]], [[0.0, 0.0], [-0.5, -1.25]]])
  # (h - obs[1] - 0.5) / 2 for dim 0, (h + 1) / 0.25 for dim 1.
  want = jnp.array([[[0.5, 2.0], [0.0, 0.0]], [[0.25, 4.0], [0.0, -1.0]]])
  z = jax.jit(normalization.normalized_history, static_argnums=0)(cfg, obs, history)
  np.testing.assert_allclose(z, want, rtol=1e-6)
  np.testing.assert_allclose(normalization.raw_history(cfg, obs, z), history, rtol=1e-6)
  # Chunks: (a - shift) / scale with no offset (it cancels in every loss term).
  chunk = jnp.array([[1.5, -0.75]])
  np.testing.assert_allclose(normalization.normalized_actions(cfg, chunk), [[0.5, 1.0]])
  np.testing.assert_allclose(
    normalization.normalized_log_std(cfg, jnp.zeros((1, 2))), [[-np.log(2.0), -np.log(0.25)]]
  )
  plain = networks.NetworkConfig()
  np.testing.assert_array_equal(normalization.normalized_history(plain, obs, history), history)
  np.testing.assert_array_equal(normalization.normalized_actions(plain, chunk), chunk)


def test_residual_obs_index_offsets_the_chunk_mean():
  # With residual_obs_index = (2, -1), action dim 0 is predicted relative to obs[2] and dim 1
  # absolutely; the parameters are the same shapes, so one params tree serves both policies.
  base = networks.NetworkConfig(L=3, p=2, hidden_sizes=(8,))
  resid = networks.NetworkConfig(L=3, p=2, hidden_sizes=(8,), residual_obs_index=(2, -1))
  pol_base = networks.make_policy(base, 4, 2, 5)
  pol_resid = networks.make_policy(resid, 4, 2, 5)
  params = pol_base.init(jax.random.PRNGKey(0))
  obs = jnp.array([[0.1, 0.2, 0.7, 0.4]])
  inputs = (obs, jnp.zeros((1, 2, 2)), jnp.ones((1, 2)), jnp.ones((1, 3), jnp.int32))
  mean_b, log_std_b = pol_base.apply(params, *inputs)
  mean_r, log_std_r = pol_resid.apply(params, *inputs)
  np.testing.assert_allclose(mean_r[..., 0] - mean_b[..., 0], 0.7, rtol=1e-5)
  np.testing.assert_allclose(mean_r[..., 1], mean_b[..., 1])
  np.testing.assert_allclose(log_std_r, log_std_b)
  assert networks.NetworkConfig.from_dict(resid.to_dict()) == resid
  with pytest.raises(ValueError, match="one entry per action dim"):
    networks.make_policy(resid, 4, 3, 5)
  with pytest.raises(ValueError, match="residual_obs_index"):
    networks.NetworkConfig(residual_obs_index=(-2,))


def test_normalizers_by_hand():
  # obs entries over the valid rows: column 0 = (1, 3) -> mean 2, std 1; column 1 constant 5
  # -> std 0, floored at min_scale; the masked row (100, 100) is ignored.
  obs = np.array([[[1.0, 5.0], [3.0, 5.0], [100.0, 100.0]]])
  mask = np.array([[True, True, False]])
  norm = normalization.obs_normalizer(obs, mask, min_scale=0.5)
  np.testing.assert_allclose(norm["obs_shift"], [2.0, 5.0])
  np.testing.assert_allclose(norm["obs_scale"], [1.0, 0.5])
  act = normalization.action_normalizer(obs[0, :2], min_scale=0.5)
  assert set(act) == {"action_shift", "action_scale"}
  with pytest.raises(ValueError, match="mask must have shape"):
    normalization.obs_normalizer(obs, mask[0])
  with pytest.raises(ValueError, match="finite"):
    normalization.obs_normalizer(obs, np.zeros_like(mask))


def test_obs_and_action_normalisation_in_the_policy():
  # The normalised policy on obs equals the plain one on (obs - shift) / scale, with its mean
  # mapped through shift_a + scale_a * mean and log-std shifted by log(scale_a).
  plain = networks.NetworkConfig(L=3, p=2, hidden_sizes=(8,))
  shift, scale = (0.5, -1.0, 2.0, 0.0), (2.0, 0.5, 1.0, 4.0)
  a_shift, a_scale = (1.0, -2.0), (0.1, 3.0)
  normed = networks.NetworkConfig(
    L=3,
    p=2,
    hidden_sizes=(8,),
    obs_shift=shift,
    obs_scale=scale,
    action_shift=a_shift,
    action_scale=a_scale,
  )
  pol_p, pol_n = networks.make_policy(plain, 4, 2, 5), networks.make_policy(normed, 4, 2, 5)
  params = pol_p.init(jax.random.PRNGKey(0))
  # obs[3] = 40 normalises to 10, beyond obs_clip = 5: the network sees 5.
  obs = jnp.array([[0.1, 0.2, 0.7, 40.0]])
  z = jnp.array([[(0.1 - 0.5) / 2.0, (0.2 + 1.0) / 0.5, (0.7 - 2.0) / 1.0, 5.0]])
  # The history is read as normalised actions, (h - shift_a) / scale_a.
  history = jnp.array([[[1.2, 1.0], [0.9, -2.0]]])
  z_history = (history - jnp.array(a_shift)) / jnp.array(a_scale)
  tail = (jnp.ones((1, 2)), jnp.ones((1, 3), jnp.int32))
  rest, rest_z = (history,) + tail, (z_history,) + tail
  mean_p, log_std_p = pol_p.apply(params, z, *rest_z)
  mean_n, log_std_n = jax.jit(pol_n.apply)(params, obs, *rest)
  np.testing.assert_allclose(
    mean_n, jnp.array(a_shift) + jnp.array(a_scale) * mean_p, rtol=1e-5, atol=1e-6
  )
  np.testing.assert_allclose(log_std_n, log_std_p + jnp.log(jnp.array(a_scale)), rtol=1e-5)
  # The critics read the same normalised observation.
  crit_p, crit_n = (
    critics_lib.make_critics(plain, 4, 2, 5),
    critics_lib.make_critics(normed, 4, 2, 5),
  )
  cparams = crit_p.init(jax.random.PRNGKey(1))
  np.testing.assert_allclose(
    crit_n.v.apply(cparams["v"], obs, *rest),
    crit_p.v.apply(cparams["v"], z, *rest_z),
    rtol=1e-5,
  )
  assert networks.NetworkConfig.from_dict(normed.to_dict()) == normed
  # A config written before normalize_history existed read raw histories.
  old = {k: v for k, v in normed.to_dict().items() if k != "normalize_history"}
  assert networks.NetworkConfig.from_dict(old).normalize_history is False
  raw_reader = networks.make_policy(dataclasses.replace(normed, normalize_history=False), 4, 2, 5)
  np.testing.assert_allclose(
    raw_reader.apply(params, obs, *rest)[0],
    jnp.array(a_shift) + jnp.array(a_scale) * pol_p.apply(params, z, *rest)[0],
    rtol=1e-5,
    atol=1e-6,
  )
  with pytest.raises(ValueError, match="observation has 5"):
    networks.make_policy(normed, 5, 2, 5)
  with pytest.raises(ValueError, match="action has 3"):
    networks.make_policy(normed, 4, 3, 5)
  with pytest.raises(ValueError, match="obs_scale finite and > 0"):
    networks.NetworkConfig(obs_shift=(0.0,), obs_scale=(0.0,))
  with pytest.raises(ValueError, match="same length"):
    networks.NetworkConfig(action_shift=(0.0,), action_scale=())
  with pytest.raises(ValueError, match="obs_clip must be > 0"):
    networks.NetworkConfig(obs_clip=0.0)
