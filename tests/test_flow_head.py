"""The flow-matching head (cfjax.flow_head) and the heads registry: the network under jit and
vmap, keyed draws, the Gaussian draw every rollout uses, the flow BC loss against its terms
computed by hand, and a smoke run of `--policy-head=flow` end to end."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cfjax import bc as bc_lib
from cfjax import data as data_lib
from cfjax import flow, flow_head, heads, losses, networks, normalization, train
from cfjax.chunking import ChunkSpec

OBS, A, VOCAB = 5, 3, 7


def _config(**kw):
  # No zero-time share unless a test asks (the by-hand pairs draw t ~ U[0, 1]).
  base = dict(L=6, p=2, hidden_sizes=(32,), embed_size=8, head="flow", flow_steps=4)
  base["flow_time_zero"] = 0.0
  return networks.NetworkConfig(**{**base, **kw})


def _state(key, batch=3, p=2):
  k1, k2 = jax.random.split(key)
  obs = jax.random.normal(k1, (batch, OBS))
  history = jax.random.normal(k2, (batch, p, A))
  mask = jnp.ones((batch, p))
  instruction = jnp.array([[1, 2, 0]] * batch, jnp.int32)
  return obs, history, mask, instruction


def test_the_registry_builds_each_head_and_refuses_mismatches():
  flow_policy = heads.make_policy(_config(), OBS, A, VOCAB)
  assert isinstance(flow_policy, flow_head.FlowPolicy) and heads.head_of(flow_policy) == "flow"
  gauss = heads.make_policy(_config(head="gaussian"), OBS, A, VOCAB)
  assert isinstance(gauss, networks.Policy) and heads.head_of(gauss) == "gaussian"
  with pytest.raises(ValueError, match="make_policy builds the Gaussian head, got .*'flow'"):
    networks.make_policy(_config(), OBS, A, VOCAB)
  with pytest.raises(ValueError, match="head must be one of \\('gaussian', 'flow'\\), got 'ddpm'"):
    _config(head="ddpm")
  with pytest.raises(ValueError, match="MLP trunk only, got trunk='transformer'"):
    _config(trunk="transformer", transformer_dim=8, transformer_heads=2)
  with pytest.raises(ValueError, match="flow_steps must be an int >= 1, got 0"):
    _config(flow_steps=0)
  # A checkpoint's config dict round-trips the head; one written before the field is Gaussian.
  assert networks.NetworkConfig.from_dict(_config().to_dict()).head == "flow"
  old = _config(head="gaussian").to_dict()
  del old["head"], old["flow_steps"]
  assert networks.NetworkConfig.from_dict(old).head == "gaussian"


def test_flow_policy_velocity_and_draws_under_jit_and_vmap():
  policy = heads.make_policy(_config(), OBS, A, VOCAB)
  params = policy.init(jax.random.PRNGKey(0))
  obs, history, mask, instruction = _state(jax.random.PRNGKey(1))
  x_t = jnp.ones((3, 6, A))
  v = jax.jit(policy.velocity)(params, obs, history, mask, instruction, x_t, jnp.full((3,), 0.3))
  assert v.shape == (3, 6, A)
  # Per-position times: the same time on every position gives the per-chunk time's velocity,
  # another time another velocity.
  v_pos = policy.velocity(params, obs, history, mask, instruction, x_t, jnp.full((3, 6), 0.3))
  np.testing.assert_allclose(v_pos, v, rtol=1e-5, atol=1e-6)
  v_other = policy.velocity(params, obs, history, mask, instruction, x_t, jnp.full((3,), 0.7))
  assert float(jnp.max(jnp.abs(v_other - v))) > 1e-4
  # A draw is keyed: the same key gives the same chunk, another key another; temperature 0 is
  # the head's conditional mean (no key used), below.
  draw = jax.jit(policy.draw, static_argnums=6)
  key = jax.random.PRNGKey(2)
  a = draw(params, obs, history, mask, instruction, key, 1.0)
  b = draw(params, obs, history, mask, instruction, key, 1.0)
  c = draw(params, obs, history, mask, instruction, jax.random.PRNGKey(3), 1.0)
  np.testing.assert_array_equal(a, b)
  assert float(jnp.max(jnp.abs(a - c))) > 1e-4
  zero = policy.draw(params, obs, history, mask, instruction, key, 0.0)
  euler = lambda p, k: flow.euler_sample(  # noqa: E731  (K Euler steps from zero noise)
    lambda x, t: p.velocity(params, obs, history, mask, instruction, x, t), jnp.zeros((3, 6, A)), k
  )
  np.testing.assert_allclose(zero, euler(policy, 1), rtol=1e-5, atol=1e-6)
  ode = heads.make_policy(_config(flow_deterministic="ode"), OBS, A, VOCAB)
  ode_zero = ode.draw(params, obs, history, mask, instruction, key, 0.0)
  np.testing.assert_allclose(ode_zero, euler(ode, 4), rtol=1e-5, atol=1e-6)
  assert float(jnp.max(jnp.abs(ode_zero - zero))) > 1e-4
  np.testing.assert_array_equal(ode.draw(params, obs, history, mask, instruction, key, 1.0), a)
  # vmapped over an outer axis of single states it equals the batch.
  one = jax.vmap(
    lambda o, h, m, i: policy.draw(params, o[None], h[None], m[None], i[None], key, 0.0)[0]
  )(obs, history, mask, instruction)
  np.testing.assert_allclose(one, zero, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("output", networks.FLOW_OUTPUTS)
def test_the_deterministic_chunk_is_the_clean_estimate_at_flow_time_0_from_zero_noise(output):
  # Hand-derived: a clean-output head's Euler step from x = 0 at t = 0 with dt = 1 lands on
  # ĉ(0, 0) (x_1 = 0 + 1 · (ĉ - 0) / (1 - 0)); a velocity head's clean estimate at t = 0 is
  # x_0 + v = v(0, 0). Either is the network's output at x_t = 0, t = 0, mapped to raw units.
  policy = heads.make_policy(
    _config(flow_output=output, action_shift=(0.1, -0.2, 0.3), action_scale=(2.0, 0.5, 1.0)),
    OBS,
    A,
    VOCAB,
  )
  params = policy.init(jax.random.PRNGKey(4))
  obs, history, mask, instruction = _state(jax.random.PRNGKey(5))
  out, _ = policy.module.apply(
    params, obs, history, mask, instruction, jnp.zeros((3, 6, A)), jnp.zeros((3,))
  )
  by_hand = np.asarray(out) * np.array([2.0, 0.5, 1.0]) + np.array([0.1, -0.2, 0.3])
  draw = jax.jit(policy.draw, static_argnums=6)
  got = draw(params, obs, history, mask, instruction, jax.random.PRNGKey(6), 0.0)
  np.testing.assert_allclose(got, by_hand, rtol=1e-5, atol=1e-6)
  # One chunk per state under vmap, as the batch.
  one = jax.vmap(
    lambda o, h, m, i: policy.draw(params, o[None], h[None], m[None], i[None], None, 0.0)[0]
  )(obs, history, mask, instruction)
  np.testing.assert_allclose(one, got, rtol=1e-5, atol=1e-6)
  with pytest.raises(ValueError, match=r"flow_deterministic must be one of \('mean', 'ode'\)"):
    _config(flow_deterministic="median")


@pytest.mark.parametrize("share, zero_input", [(0.5, "zero"), (0.5, "noise"), (0.0, "zero")])
def test_the_zero_time_share_trains_the_mean_chunk_at_its_own_input(share, zero_input):
  # Hand-derived: the training pairs' ε is the standard normal of key_noise and t the head's
  # sample_times of key_time. With a share q > 0 read at "zero", the pairs at t = 0 get ε = 0,
  # so x_t = 0 there and the denoiser's estimate on them is the mean chunk
  # (mean_normalized) itself; "noise" and q = 0 leave ε as drawn (q = 0: the earlier pairs).
  net = _config(flow_time_zero=share, flow_time_zero_input=zero_input)
  policy = heads.make_policy(net, OBS, A, VOCAB)
  params = policy.init(jax.random.PRNGKey(0))
  state = _state(jax.random.PRNGKey(1), batch=16)
  z = jax.random.normal(jax.random.PRNGKey(2), (16, 6, A))
  k_noise, k_time = jax.random.PRNGKey(3), jax.random.PRNGKey(4)
  pairs = jax.jit(lambda kn: flow_head.training_noise_and_times(net, kn, k_time, z))
  noise, t = pairs(k_noise)
  drawn = jax.random.normal(k_noise, z.shape)
  np.testing.assert_array_equal(t, flow.sample_times(k_time, 16, "uniform", zero_share=share))
  at_zero = np.asarray(t) == 0
  if share and zero_input == "zero":
    assert 0 < at_zero.sum() < 16
    np.testing.assert_array_equal(noise[at_zero], 0.0)
    np.testing.assert_array_equal(noise[~at_zero], drawn[~at_zero])
    x_t = flow.interpolate(noise, z, t)
    np.testing.assert_array_equal(x_t[at_zero], 0.0)
    estimate, _ = policy.denoise(params, *state, x_t, t)
    mean = policy.mean_normalized(params, *state)
    np.testing.assert_allclose(estimate[at_zero], mean[at_zero], rtol=1e-5, atol=1e-6)
    # AWAC's likelihood (heads.chunk_gaussian) reads the same pairs from its key's split.
    chunk = policy.raw_chunk(state[0], z)
    got, _ = heads.chunk_gaussian(policy, params, *state, chunk, jax.random.PRNGKey(5))
    kn, kt = jax.random.split(jax.random.PRNGKey(5))
    e, tt = flow_head.training_noise_and_times(net, kn, kt, z)
    by_hand, _ = policy.denoise(params, *state, flow.interpolate(e, z, tt), tt)
    np.testing.assert_allclose(got, policy.raw_chunk(state[0], by_hand), rtol=1e-5, atol=1e-5)
  else:
    np.testing.assert_array_equal(noise, drawn)
  # One key per row under vmap gives each row its own pairs, as the batch of one key would.
  batched = jax.vmap(lambda kn: pairs(kn)[0])(jax.random.split(k_noise, 2))
  np.testing.assert_array_equal(batched[0], pairs(jax.random.split(k_noise, 2)[0])[0])
  with pytest.raises(ValueError, match=r"flow_time_zero_input must be one of \('zero', 'noise'\)"):
    _config(flow_time_zero_input="eps")


def test_the_head_s_data_space_is_the_normalised_chunk_relative_to_the_residual_offset():
  cfg = _config(
    action_shift=(1.0, -2.0, 0.5), action_scale=(2.0, 0.5, 4.0), residual_obs_index=(0, -1, 2)
  )
  policy = heads.make_policy(cfg, OBS, A, VOCAB)
  obs = jnp.arange(2 * OBS, dtype=jnp.float32).reshape(2, OBS)
  chunk = jax.random.normal(jax.random.PRNGKey(4), (2, 6, A))
  z = policy.normalized_chunk(obs, chunk)
  offset = jnp.stack([obs[:, 0], jnp.zeros(2), obs[:, 2]], axis=-1)[:, None, :]
  expected = (chunk - offset - jnp.array([1.0, -2.0, 0.5])) / jnp.array([2.0, 0.5, 4.0])
  np.testing.assert_allclose(z, expected, rtol=1e-6)
  np.testing.assert_allclose(policy.raw_chunk(obs, z), chunk, rtol=1e-5, atol=1e-5)


def test_the_gaussian_draw_is_the_mean_plus_scaled_noise_of_one_key_per_chunk():
  policy = heads.make_policy(_config(head="gaussian"), OBS, A, VOCAB)
  params = policy.init(jax.random.PRNGKey(0))
  state = _state(jax.random.PRNGKey(1))
  mean, log_std = policy.apply(params, *state)
  key = jax.random.PRNGKey(5)
  noise = jnp.stack([jax.random.normal(k, (6, A)) for k in jax.random.split(key, 3)])
  got = heads.draw(policy, params, *state, key, 0.3)
  np.testing.assert_allclose(got, mean + 0.3 * jnp.exp(log_std) * noise, rtol=1e-6)
  np.testing.assert_array_equal(heads.draw(policy, params, *state, key, 0.0), mean)

  class OwnPolicy:  # only the Gaussian protocol: apply -> (mean, log_std)
    config = policy.config

    def apply(self, *args):
      return policy.apply(*args)

  np.testing.assert_array_equal(heads.draw(OwnPolicy(), params, *state, key, 0.3), got)


def _pair_batch(key, batch=4, L=6, p=2):
  ks = jax.random.split(key, 4)
  return data_lib.ChunkPairBatch(
    obs=jax.random.normal(ks[0], (batch, 2, OBS)),
    history=jax.random.normal(ks[1], (batch, 2, p, A)),
    history_mask=jnp.ones((batch, 2, p)),
    instruction=jnp.ones((batch, 2, 3), jnp.int32),
    target=jax.random.normal(ks[2], (batch, 2, L, A)),
    target_mask=jnp.ones((batch, 2, L)).at[0, 1, 4:].set(0.0),
    episode=jnp.zeros((batch,), jnp.int32),
    t=jnp.full((batch,), 2, jnp.int32),
  )


def test_flow_bc_loss_is_the_flow_matching_loss_plus_the_terms_on_the_clean_estimates():
  policy = heads.make_policy(_config(p=0, flow_output="velocity"), OBS, A, VOCAB)
  params = policy.init(jax.random.PRNGKey(0))
  batch = _pair_batch(jax.random.PRNGKey(6), p=0)
  spec = ChunkSpec(6, 4)
  config = bc_lib.BCConfig(lambda_prior=0.0)
  key = jax.random.PRNGKey(7)
  loss, metrics = jax.jit(
    lambda prm: bc_lib.bc_loss(prm, prm, batch, key, 0, policy=policy, spec=spec, config=config)
  )(params)
  # By hand, with the keys the loss splits: per window noise and time, the flow-matching loss,
  # the clean estimates ĉ = x_t + (1 - t) v in the loss units, then L_sup's structure.
  _, k_noise, k_time = jax.random.split(key, 3)
  obs = batch.obs.reshape(8, OBS)
  z = policy.normalized_chunk(obs, batch.target.reshape(8, 6, A))
  noise = jax.random.normal(k_noise, z.shape)
  t = jax.random.uniform(k_time, (8,))
  x_t = flow.interpolate(noise, z, t)
  flat = lambda x: x.reshape((8,) + x.shape[2:])  # noqa: E731
  v = policy.velocity(
    params, obs, flat(batch.history), flat(batch.history_mask), flat(batch.instruction), x_t, t
  )
  mask = batch.target_mask.reshape(8, 6)
  fm = np.array([float(flow.flow_matching_loss(v[i], noise[i], z[i], mask[i])) for i in range(8)])
  fm = fm.reshape(4, 2)
  chunk = flow.clean_estimate(x_t, v, t).reshape(4, 2, 6, A)
  cfg = config.loss
  total = 0.0
  for i in range(4):
    cont = [
      float(
        losses.continuity_loss(chunk[i, w], batch.target_mask[i, w], cfg.lambda_tv, cfg.lambda_d2)[
          0
        ]
      )
      for w in (0, 1)
    ]
    seam_mask = batch.target_mask[i, 1] * jnp.concatenate(
      [batch.target_mask[i, 0, spec.S :], jnp.zeros(spec.S)]
    )
    seam = float(
      losses.seam_loss(chunk[i, 0], chunk[i, 1], spec, seam_mask, lambda_b=cfg.lambda_b)[0]
    )
    total += 0.5 * (fm[i, 0] + fm[i, 1]) + 0.5 * (cont[0] + cont[1]) + seam
  assert float(loss) == pytest.approx(total / 4, rel=1e-5)
  assert float(metrics["bc/flow"]) == pytest.approx(fm[:, 1].mean(), rel=1e-5)
  assert float(metrics["seam/loss"]) > 0 and float(metrics["cont/loss"]) > 0
  # The terms take gradient through the velocity network.
  grads = jax.grad(
    lambda prm: bc_lib.bc_loss(prm, prm, batch, key, 0, policy=policy, spec=spec, config=config)[0]
  )(params)
  assert float(jnp.sqrt(sum(jnp.sum(g**2) for g in jax.tree_util.tree_leaves(grads)))) > 0


_TIMES_BY_HAND = {  # the training flow times of 8 pairs from a key (cfjax.flow.sample_times)
  "uniform": lambda k: jax.random.uniform(k, (8,)),
  "beta": lambda k: 0.999 * (1.0 - jax.random.beta(k, 1.5, 1.0, (8,))),
  # uniform, each time 0 where a second uniform from fold_in(key, 1) is below the share 0.5
  "uniform, zero 0.5": lambda k: jnp.where(
    jax.random.uniform(jax.random.fold_in(k, 1), (8,)) < 0.5, 0.0, jax.random.uniform(k, (8,))
  ),
}


@pytest.mark.parametrize(
  "time_dist, zero_input",
  [(name, "zero") for name in _TIMES_BY_HAND] + [("uniform, zero 0.5", "noise")],
)
def test_a_clean_output_flow_bc_loss_is_the_bc_likelihood_of_its_clean_estimate(
  time_dist, zero_input
):
  # flow_output="clean": the network's ĉ and log-std at (x_t, t) take the Gaussian head's
  # whole L_sup. With the λ terms off and the MSE, that is the squared error of ĉ (summed
  # over valid entries) averaged over the two windows and the batch, by hand; t is drawn from
  # the head's flow_time_dist. The pairs of a zero-time share read x = 0 (the default
  # flow_time_zero_input) or ε.
  dist, _, zero = time_dist.partition(", zero ")
  net = _config(
    p=0, flow_time_dist=dist, flow_time_zero=float(zero or 0), flow_time_zero_input=zero_input
  )
  policy = heads.make_policy(net, OBS, A, VOCAB)
  params = policy.init(jax.random.PRNGKey(0))
  assert "log_std" in params["params"] and "clean" in params["params"]
  batch = _pair_batch(jax.random.PRNGKey(6), p=0)
  spec = ChunkSpec(6, 4)
  key = jax.random.PRNGKey(7)

  def loss_of(kind, **lam):
    sup = losses.SupervisedLossConfig(bc_kind=kind, **lam)
    config = bc_lib.BCConfig(lambda_prior=0.0, loss=sup)
    return jax.jit(
      lambda prm: bc_lib.bc_loss(prm, prm, batch, key, 0, policy=policy, spec=spec, config=config)
    )(params)

  _, k_noise, k_time = jax.random.split(key, 3)
  obs = batch.obs.reshape(8, OBS)
  z = policy.normalized_chunk(obs, batch.target.reshape(8, 6, A))
  t = _TIMES_BY_HAND[time_dist](k_time)
  noise = jax.random.normal(k_noise, z.shape)
  if zero and zero_input == "zero":
    noise = noise * (t != 0)[:, None, None]
    assert 0 < int((t == 0).sum()) < 8  # both kinds of pair are in the batch
  x_t = flow.interpolate(noise, z, t)
  flat = lambda x: x.reshape((8,) + x.shape[2:])  # noqa: E731
  state = (obs, flat(batch.history), flat(batch.history_mask), flat(batch.instruction))
  clean, log_std = policy.denoise(params, *state, x_t, t)
  # ĉ's error is the same in the head's data space and the loss units (the offset cancels).
  err = np.asarray(clean - z) ** 2  # [8, 6, A]
  mask = np.asarray(batch.target_mask).reshape(8, 6)
  per_window = (err.sum(-1) * mask).sum(-1)  # summed over valid entries (losses.squared_error)
  zero = dict(lambda_tv=0.0, lambda_d2=0.0, lambda_b=0.0)
  loss, metrics = loss_of("mse", **zero)
  assert float(loss) == pytest.approx(per_window.reshape(4, 2).mean(), rel=1e-5)
  assert float(metrics["bc/mae"]) > 0
  # Under the NLL the log-std acts: its value is the Gaussian head's loss on (ĉ, log σ).
  nll, _ = loss_of("nll", **zero)
  cfg = losses.SupervisedLossConfig(**zero)
  pairs = [x.reshape(4, 2, 6, A) for x in (clean, log_std, z)]
  by_hand, _ = losses.supervised_loss_batch(
    *(x[:, 0] for x in pairs),
    batch.target_mask[:, 0],
    *(x[:, 1] for x in pairs),
    batch.target_mask[:, 1],
    spec,
    cfg,
  )
  assert float(nll) == pytest.approx(float(by_hand), rel=1e-5)
  # With the paper's λ's the seam and continuity terms add, through ĉ.
  full, full_metrics = loss_of("nll")
  assert float(full) > float(nll) and float(full_metrics["seam/loss"]) > 0


def test_a_clean_output_head_s_velocity_points_at_its_estimate():
  policy = heads.make_policy(_config(), OBS, A, VOCAB)
  params = policy.init(jax.random.PRNGKey(0))
  state = _state(jax.random.PRNGKey(1))
  x_t = jax.random.normal(jax.random.PRNGKey(2), (3, 6, A))
  t = jnp.array([0.0, 0.4, 0.75])
  clean, log_std = policy.denoise(params, *state, x_t, t)
  cfg = policy.config
  assert float(log_std.min()) >= cfg.log_std_min and float(log_std.max()) <= cfg.log_std_max
  v = policy.velocity(params, *state, x_t, t)
  np.testing.assert_allclose(v, (clean - x_t) / (1.0 - t)[:, None, None], rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(flow.clean_estimate(x_t, v, t), clean, rtol=1e-5, atol=1e-5)
  # A velocity head's estimate is ĉ = x_t + (1 - t) v, and it has no log-std.
  vel = heads.make_policy(_config(flow_output="velocity"), OBS, A, VOCAB)
  vp = vel.init(jax.random.PRNGKey(0))
  est, none = vel.denoise(vp, *state, x_t, t)
  assert none is None
  np.testing.assert_allclose(
    est, flow.clean_estimate(x_t, vel.velocity(vp, *state, x_t, t), t), rtol=1e-6
  )
  with pytest.raises(ValueError, match="flow_output must be one of \\('clean', 'velocity'\\)"):
    _config(flow_output="epsilon")
  old = _config().to_dict()
  del old["flow_output"]
  with pytest.raises(ValueError, match="predates NetworkConfig.flow_output"):
    networks.NetworkConfig.from_dict(old)


def test_the_residual_trunk_corrects_a_state_only_chunk_and_the_joint_one_loads_old_params():
  state = _state(jax.random.PRNGKey(3))
  x_t = jax.random.normal(jax.random.PRNGKey(4), (3, 6, A))
  t = jnp.array([0.1, 0.5, 0.9])
  assert _config().flow_trunk == "joint"  # the default, and what checkpoints before it hold
  policy = heads.make_policy(_config(flow_trunk="residual"), OBS, A, VOCAB)
  params = policy.init(jax.random.PRNGKey(0))
  inner = params["params"]
  assert set(inner) == {"encoder", "trunk", "clean_base", "denoiser", "clean", "log_std"}
  assert inner["trunk"]["dense_0"]["kernel"].shape[0] == OBS + 2 * A + 2 + 8  # state only
  # With the correction's output layer zero, ĉ is the state-only chunk, whatever x_t and t.
  zeroed = jax.tree_util.tree_map(lambda x: x, params)
  zeroed["params"]["clean"] = jax.tree_util.tree_map(jnp.zeros_like, inner["clean"])
  denoise = jax.jit(policy.denoise)
  clean, _ = denoise(zeroed, *state, x_t, t)
  clean_other, _ = denoise(zeroed, *state, -3.0 * x_t, jnp.array([0.9, 0.0, 0.3]))
  np.testing.assert_allclose(clean, clean_other, rtol=1e-6)
  assert not np.allclose(denoise(params, *state, x_t, t)[0], denoise(params, *state, -x_t, t)[0])
  # The joint trunk's parameters are the first flow head's: its checkpoints restore into it.
  joint = heads.make_policy(_config(), OBS, A, VOCAB)
  joint_params = joint.init(jax.random.PRNGKey(0))["params"]
  assert set(joint_params) == {"encoder", "trunk", "clean", "log_std"}
  old = _config().to_dict()
  del old["flow_trunk"]
  assert networks.NetworkConfig.from_dict(old).flow_trunk == "joint"
  with pytest.raises(ValueError, match="flow_trunk must be one of \\('joint', 'residual'\\)"):
    _config(flow_trunk="split")


def test_chunk_time_input_is_one_set_of_grid_features_and_each_position_s_offset():
  # L = 6, size 8, K = 4: periods geometric from 4 down to the Euler step 1/4, once per chunk.
  L, size, K = 6, 8, 4
  t = jnp.array([0.0, 0.5, 0.75])
  got = np.asarray(
    jax.jit(flow_head.time_input, static_argnums=(1, 2, 3, 4))(t, L, size, "chunk", K)
  )
  assert got.shape == (3, size + L)
  periods = 4.0 * (0.25 / 4.0) ** (np.arange(4) / 3)
  angles = np.asarray(t)[:, None] * 2 * np.pi / periods
  np.testing.assert_allclose(got[:, :size], np.c_[np.sin(angles), np.cos(angles)], atol=1e-6)
  np.testing.assert_array_equal(got[:, size:], 0.0)  # one time per chunk: no offsets
  # Training-time RTC's per-position times: a clean prefix (t = 1) on the first d positions.
  prefix = flow.prefix_times(t, L, jnp.array([0, 2, 5]))
  got = np.asarray(flow_head.time_input(prefix, L, size, "chunk", K))
  np.testing.assert_allclose(got[:, :size], np.c_[np.sin(angles), np.cos(angles)], atol=1e-6)
  offsets = np.zeros((3, L))
  offsets[1, :2] = 0.5
  offsets[2, :5] = 0.25
  np.testing.assert_allclose(got[:, size:], offsets, atol=1e-7)
  # The earlier input: every position's features, π0's periods.
  old = flow_head.time_input(prefix, L, size, "position", K)
  np.testing.assert_allclose(old, flow_head.time_features(prefix, size).reshape(3, -1))


def test_flow_checkpoints_from_before_the_chunk_time_input_keep_their_network():
  policy = heads.make_policy(_config(), OBS, A, VOCAB)
  trunk_in = OBS + 2 * A + 2 + 8 + 6 * A  # state, then x_t
  shape = lambda p: p.init(jax.random.PRNGKey(0))["params"]["trunk"]["dense_0"]["kernel"].shape
  assert shape(policy) == (trunk_in + 8 + 6, 32)  # one feature set and L offsets
  old = _config().to_dict()
  del old["flow_time_input"]
  stored = networks.NetworkConfig.from_dict(old)
  assert stored.flow_time_input == "position"
  # and its deterministic chunk stays the Euler integral it was evaluated with.
  del old["flow_deterministic"]
  assert networks.NetworkConfig.from_dict(old).flow_deterministic == "ode"
  # and a zero-time share, if it had one, keeps reading the noise it was trained on.
  del old["flow_time_zero_input"]
  assert networks.NetworkConfig.from_dict(old).flow_time_zero_input == "noise"
  assert shape(heads.make_policy(stored, OBS, A, VOCAB)) == (trunk_in + 6 * 8, 32)
  gaussian = networks.NetworkConfig(L=6, p=2).to_dict()
  del gaussian["flow_time_input"]
  assert networks.NetworkConfig.from_dict(gaussian).flow_time_input == "position"  # unused
  with pytest.raises(ValueError, match=r"flow_time_input must be one of \('chunk', 'position'\)"):
    _config(flow_time_input="token")


def test_time_features_span_periods_from_4e_3_to_4():
  # sin(ω t) ≈ ω t at a tiny t: the angular frequencies are 2π / period, the periods
  # geometric from 4 down to 4e-3 (π0's); none faster, so no feature aliases the Euler grid.
  size = 32
  tiny = 1e-6
  omega = np.asarray(flow_head.time_features(jnp.array(tiny), size))[: size // 2] / tiny
  periods = 2 * np.pi / omega
  np.testing.assert_allclose(periods[[0, -1]], [4.0, 4e-3], rtol=1e-3)
  np.testing.assert_allclose(periods[1:] / periods[:-1], (1e-3) ** (1 / 15), rtol=1e-3)
  feats = flow_head.time_features(jnp.array([0.0, 0.5]), size)
  np.testing.assert_allclose(feats[0], np.r_[np.zeros(16), np.ones(16)], atol=1e-7)


def test_flow_bc_with_a_history_corrupts_it_toward_the_ema_actor_s_deterministic_chunk():
  policy = heads.make_policy(_config(p=2), OBS, A, VOCAB)
  params = policy.init(jax.random.PRNGKey(0))
  batch = _pair_batch(jax.random.PRNGKey(8))
  config = bc_lib.BCConfig(updates_per_call=2, batch_size=4)
  loss, metrics = bc_lib.bc_loss(
    params,
    params,
    batch,
    jax.random.PRNGKey(9),
    10**6,
    policy=policy,
    spec=ChunkSpec(6, 4),
    config=config,
  )
  assert np.isfinite(float(loss)) and float(metrics["bc/alpha"]) == pytest.approx(0.25)
  fit = bc_lib.clean_window_chunks(policy, params, batch)
  assert fit[1] is None and fit[0].shape == (4, 6, A)
  np.testing.assert_allclose(
    fit[0],
    normalization.normalized_actions(
      policy.config,
      policy.draw(
        params,
        batch.obs[:, 1],
        batch.history[:, 1],
        batch.history_mask[:, 1],
        batch.instruction[:, 1],
        jax.random.PRNGKey(0),
        0.0,
      ),
    ),
    rtol=1e-6,
  )
  # Window 0 (S steps earlier): its own state and targets.
  first = bc_lib.clean_window_chunks(policy, params, batch, 0)
  state0 = (batch.obs[:, 0], batch.history[:, 0], batch.history_mask[:, 0], batch.instruction[:, 0])
  draw0 = policy.draw(params, *state0, jax.random.PRNGKey(0), 0.0)
  np.testing.assert_allclose(first[0], normalization.normalized_actions(policy.config, draw0))
  np.testing.assert_allclose(
    first[2], normalization.normalized_actions(policy.config, batch.target[:, 0])
  )


def test_cli_flow_head_trains_by_bc_and_awac_and_evaluates(tmp_path, capsys):
  argv = [
    "--env=arm_reach",
    "--preset=smoke",
    "--eval-executors=chunkflow,none,rtc,bid,bid_contrast",
  ]
  argv += ["--flow-steps=4", "--bid-samples=4"]
  with pytest.raises(SystemExit) as exit_info:
    train.main([*argv, f"--out={tmp_path / 'a'}", "--policy-head=flow", "--flow-output=velocity"])
  assert exit_info.value.code == 2
  err = capsys.readouterr().err
  assert "--policy-head=flow --flow-output=velocity with --awac-iters=1" in err
  assert not (tmp_path / "a").exists()
  out = tmp_path / "run"
  assert train.main([*argv, f"--out={out}", "--policy-head=flow"]) == 0  # BC, then AWAC
  results = json.loads((out / "results.json").read_text())
  assert set(results["final"]) == {"chunkflow", "none", "rtc", "bid", "bid_contrast"}
  metrics = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
  awac_rows = [m for m in metrics if any(k.startswith("awac/") for k in m)]
  assert awac_rows and all(np.isfinite(m.get("awac/actor_loss", 0.0)) for m in awac_rows)
  assert 0.0 <= results["final"]["chunkflow"]["success"] <= 1.0
  stored = json.loads((out / "config.json").read_text())
  assert stored["policy_head"] == "flow" and stored["flow_deterministic"] == "mean"
  # Its checkpoint re-evaluated as a user does: by default its own row; under the Euler
  # integral from zero noise other actions.
  from experiments import eval_checkpoint  # pylint: disable=import-outside-toplevel

  ev = tmp_path / "ev"
  again = ["--run", str(out), "--stage", "awac_final", "--executors", "chunkflow", f"--out={ev}"]
  rows = {}
  for extra in ([], ["--flow-deterministic", "ode"]):
    assert eval_checkpoint.main([*again, *extra]) == 0
    rows[len(extra)] = json.loads(ev.with_suffix(".json").read_text())["table"]["chunkflow"]
  own = results["final"]["chunkflow"]
  assert {k: rows[0][k] for k in own if not k.startswith("arl")} == {
    k: own[k] for k in own if not k.startswith("arl")
  }
  assert rows[2]["msd1"] != own["msd1"]
  # Resuming it as a Gaussian run is refused, naming the flag.
  capsys.readouterr()
  gaussian = [*argv[:2], "--eval-executors=chunkflow,none", "--policy-head=gaussian"]
  code = train.main([*gaussian, f"--out={out}", "--resume", "--awac-iters=0"])
  assert code == 2 and "policy" in capsys.readouterr().err
  # BID's contrast against the BC checkpoint needs AWAC.
  with pytest.raises(SystemExit) as exit_info:
    train.main([*argv, f"--out={tmp_path / 'b'}", "--policy-head=flow", "--awac-iters=0"])
  assert exit_info.value.code == 2
  assert "['bid_contrast'] contrast the final policy against its BC checkpoint" in (
    capsys.readouterr().err
  )
  assert not (tmp_path / "b").exists()


def test_guide_is_the_previous_plan_on_the_new_chunk_s_positions_with_rtc_s_mask():
  from cfjax import chunking

  spec = ChunkSpec(6, 4, 1)  # S = 2
  ex = chunking.make_executor("rtc", spec, guidance_schedule="linear")
  state = ex.init(A)
  target, weights = jax.jit(ex.guide)(state)
  np.testing.assert_array_equal(weights, np.zeros(6))  # no plan yet
  c0 = jnp.arange(6 * A, dtype=jnp.float32).reshape(6, A)
  state = ex.update(state, c0)
  for _ in range(spec.S):
    state, _ = ex.act(state)
  target, weights = ex.guide(state)
  np.testing.assert_allclose(target[:4], c0[2:6])  # plan[S + j] for j < O
  np.testing.assert_allclose(weights, [1, 3 / 4, 2 / 4, 1 / 4, 0, 0])  # d = 1, O = 4, linear
  # The executor itself commits like `latest`: the frozen d steps keep the old plan.
  c1 = -jnp.ones((6, A))
  state = ex.update(state, c1)
  np.testing.assert_allclose(state.chunks[0, 0], c0[2])
  np.testing.assert_allclose(state.chunks[0, 1:], c1[1:])
  with pytest.raises(ValueError, match="max_guidance .* must be > 0, got 0.0"):
    chunking.make_executor("rtc", spec, max_guidance=0.0)
  with pytest.raises(ValueError, match="num_samples .* must be an int >= 1, got 0"):
    chunking.make_executor("bid", spec, num_samples=0)


def _flow_and_plan():
  from cfjax import chunking

  policy = heads.make_policy(_config(p=0), OBS, A, VOCAB)
  params = policy.init(jax.random.PRNGKey(0))
  obs, history, mask, instruction = _state(jax.random.PRNGKey(1), p=0)
  spec = ChunkSpec(6, 4, 1)
  plan = jax.random.normal(jax.random.PRNGKey(2), (6, A)) * 3.0
  return chunking, policy, params, (obs, history, mask, instruction), spec, plan


def _empty_and_planned(ex, plan, batch=3):
  """``ex``'s state before any chunk and after ``plan`` was committed and S steps executed,
  each stacked ``batch`` times, and the latter's guide ``(target, weights)``."""
  stack = lambda st: jax.tree_util.tree_map(lambda x: jnp.stack([x] * batch), st)  # noqa: E731
  one = ex.update(ex.init(A), plan)
  for _ in range(ex.spec.S):
    one, _ = ex.act(one)
  return stack(ex.init(A)), stack(one), ex.guide(one)


def test_rtc_draw_for_is_the_plain_draw_without_a_plan_and_pulled_toward_it_with_one():
  chunking, policy, params, state, spec, plan = _flow_and_plan()
  key = jax.random.PRNGKey(3)
  errors = []
  for beta in (0.5, 2.0, 5.0):  # (much larger β overshoots at K = 4 Euler steps)
    ex = chunking.make_executor("rtc", spec, max_guidance=beta)
    empty, planned, (target, _) = _empty_and_planned(ex, plan)
    first = heads.draw_for(ex, policy, params, *state, empty, key, 1.0)
    np.testing.assert_allclose(first, policy.draw(params, *state, key, 1.0), rtol=1e-5, atol=1e-6)
    guided = jax.jit(lambda s, e=ex: heads.draw_for(e, policy, params, *state, s, key, 1.0))(
      planned
    )
    errors.append(float(jnp.mean(jnp.abs(guided[:, :2] - target[None, :2]))))
  plain = float(jnp.mean(jnp.abs(first[:, :2] - target[None, :2])))
  assert plain > errors[0] > errors[1] > errors[2]
  gauss = heads.make_policy(_config(head="gaussian", p=0), OBS, A, VOCAB)
  with pytest.raises(ValueError, match="needs --policy-head=flow, got the gaussian head"):
    heads.draw_for(ex, gauss, gauss.init(key), *state, planned, key, 1.0)


def test_bid_draw_for_keeps_the_sample_closest_to_the_plan():
  chunking, policy, params, state, spec, plan = _flow_and_plan()
  ex = chunking.make_executor("bid", spec, num_samples=5)
  _, planned, (target, weights) = _empty_and_planned(ex, plan)
  key = jax.random.PRNGKey(4)
  chosen = jax.jit(lambda s: heads.draw_for(ex, policy, params, *state, s, key, 0.0))(planned)
  samples = [policy.draw(params, *state, jax.random.fold_in(key, i), 1.0) for i in range(5)]
  cost = np.array(
    [
      [float(jnp.sum(jnp.linalg.norm(s[b] - target, axis=-1) * weights)) for b in range(3)]
      for s in samples
    ]
  )
  for b in range(3):
    np.testing.assert_allclose(chosen[b], samples[int(np.argmin(cost[:, b]))][b], rtol=1e-4)
  # The Gaussian head draws its N samples from its Gaussian.
  gauss = heads.make_policy(_config(head="gaussian", p=0), OBS, A, VOCAB)
  gp = gauss.init(key)
  out = heads.draw_for(ex, gauss, gp, *state, planned, key, 0.0)
  draws = [heads.draw(gauss, gp, *state, jax.random.fold_in(key, i), 1.0) for i in range(5)]
  for b in range(3):
    assert any(bool(jnp.allclose(out[b], d[b])) for d in draws)


def test_bid_with_forward_contrast_minimises_coherence_plus_contrast_against_the_weak_policy():
  # K = 2 of N = 4: positives are the 2 most coherent strong draws, negatives the 2 most
  # coherent weak draws (keys folded on from N); the choice minimises backward coherence plus
  # mean distance to the positives minus mean distance to the negatives, in normalised units.
  chunking, policy, params, state, spec, plan = _flow_and_plan()
  weak = policy.init(jax.random.PRNGKey(9))
  ex = chunking.make_executor("bid", spec, num_samples=4, num_references=2)
  assert ex.contrasts and not chunking.make_executor("bid", spec).contrasts
  assert "num_references" not in chunking.make_executor("bid", spec).config()  # as before K
  assert ex.config()["num_references"] == 2
  _, planned, (target, weights) = _empty_and_planned(ex, plan)
  key = jax.random.PRNGKey(4)
  both = heads.ContrastParams(params, weak)
  chosen = jax.jit(lambda s, p: heads.draw_for(ex, policy, p, *state, s, key, 0.0))(planned, both)
  units = lambda x: np.asarray(normalization.normalized_actions(policy.config, x))  # noqa: E731
  strong = [policy.draw(params, *state, jax.random.fold_in(key, i), 1.0) for i in range(4)]
  weak_draws = [policy.draw(weak, *state, jax.random.fold_in(key, 4 + i), 1.0) for i in range(4)]
  su, wu = [units(x) for x in strong], [units(x) for x in weak_draws]
  tu, w = units(target), np.asarray(weights)

  def back(x, b):
    return float(np.sum(np.linalg.norm(x[b] - tu, axis=-1) * w))

  def dist(x, refs, b):
    return np.mean([np.sum(np.linalg.norm(x[b] - r[b], axis=-1)) for r in refs])

  for b in range(3):
    pos = [su[i] for i in np.argsort([back(x, b) for x in su])[:2]]
    neg = [wu[i] for i in np.argsort([back(x, b) for x in wu])[:2]]
    score = [back(x, b) + dist(x, pos, b) - dist(x, neg, b) for x in su]
    np.testing.assert_allclose(chosen[b], strong[int(np.argmin(score))][b], rtol=1e-4, atol=1e-6)
  with pytest.raises(ValueError, match="contrasts against a weaker policy: params must be"):
    heads.draw_for(ex, policy, params, *state, planned, key, 0.0)
  plain = chunking.make_executor("bid", spec, num_samples=4)
  with pytest.raises(ValueError, match="draws from one policy"):
    heads.draw_for(plain, policy, both, *state, planned, key, 0.0)
  with pytest.raises(ValueError, match="num_references=5 must be <= num_samples=4"):
    chunking.make_executor("bid", spec, num_samples=4, num_references=5)
  with pytest.raises(ValueError, match="num_references .* must be an int >= 0, got -1"):
    chunking.make_executor("bid", spec, num_references=-1)


def test_rtc_train_draws_with_the_plan_s_frozen_steps_given_clean():
  chunking, policy, params, state, _, plan = _flow_and_plan()
  spec = ChunkSpec(6, 4, 2)  # d = 2 frozen steps
  ex = chunking.make_executor("rtc_train", spec)
  assert ex.proposal == "prefix"
  key = jax.random.PRNGKey(3)
  empty, planned, (target, _) = _empty_and_planned(ex, plan)
  first = heads.draw_for(ex, policy, params, *state, empty, key, 1.0)  # no plan: d = 0
  np.testing.assert_allclose(first, policy.draw(params, *state, key, 1.0), rtol=1e-5, atol=1e-6)
  got = jax.jit(lambda s: heads.draw_for(ex, policy, params, *state, s, key, 1.0))(planned)
  np.testing.assert_allclose(got[:, :2], jnp.broadcast_to(target[:2], (3, 2, A)), rtol=1e-5)
  # The rest is integrated with the prefix in the network's input at flow time 1: it differs
  # from the unconditioned draw's.
  assert float(jnp.max(jnp.abs(got[:, 2:] - first[:, 2:]))) > 1e-4
  gauss = heads.make_policy(_config(head="gaussian", p=0), OBS, A, VOCAB)
  with pytest.raises(ValueError, match="needs --policy-head=flow, got the gaussian head"):
    heads.draw_for(ex, gauss, gauss.init(key), *state, planned, key, 1.0)


def test_rtc_train_bc_gives_each_window_a_clean_prefix_left_out_of_its_loss():
  # BCConfig.rtc_train_delay = D: d ~ U{0..D} per window (key fold_in(key, 3)), flow time 1 and
  # x = z on the first d positions, and the MSE by hand over the remaining valid positions.
  policy = heads.make_policy(_config(p=0), OBS, A, VOCAB)
  params = policy.init(jax.random.PRNGKey(0))
  batch = _pair_batch(jax.random.PRNGKey(6), p=0)
  spec = ChunkSpec(6, 4)
  key = jax.random.PRNGKey(7)
  zero = dict(lambda_tv=0.0, lambda_d2=0.0, lambda_b=0.0)
  sup = losses.SupervisedLossConfig(bc_kind="mse", **zero)
  config = bc_lib.BCConfig(lambda_prior=0.0, loss=sup, rtc_train_delay=3)
  loss, _ = bc_lib.bc_loss(params, params, batch, key, 0, policy=policy, spec=spec, config=config)
  _, k_noise, k_time = jax.random.split(key, 3)
  d = jax.random.randint(jax.random.fold_in(key, 3), (8,), 0, 4)
  assert len(set(np.asarray(d).tolist())) > 1
  obs = batch.obs.reshape(8, OBS)
  z = policy.normalized_chunk(obs, batch.target.reshape(8, 6, A))
  t = flow.prefix_times(jax.random.uniform(k_time, (8,)), 6, d)
  x_t = flow.interpolate(jax.random.normal(k_noise, z.shape), z, t)
  np.testing.assert_array_equal(np.asarray(x_t)[0, : int(d[0])], np.asarray(z)[0, : int(d[0])])
  flat = lambda x: x.reshape((8,) + x.shape[2:])  # noqa: E731
  state = (obs, flat(batch.history), flat(batch.history_mask), flat(batch.instruction))
  clean, _ = policy.denoise(params, *state, x_t, t)
  mask = np.asarray(batch.target_mask).reshape(8, 6) * (
    np.arange(6)[None] >= np.asarray(d)[:, None]
  )
  err = (np.asarray(clean - z) ** 2).sum(-1)
  assert float(loss) == pytest.approx(float((err * mask).sum(-1).mean()), rel=1e-5)
  with pytest.raises(ValueError, match="rtc_train_delay must be an int >= 0, got -1"):
    bc_lib.BCConfig(rtc_train_delay=-1)


def test_contrast_params_are_the_bc_checkpoint_s_only_for_a_contrasting_executor(tmp_path):
  from cfjax import chunking, finished_runs

  spec = ChunkSpec(6, 4, 0)
  plain = {"bid": chunking.make_executor("bid", spec, num_samples=4)}
  contrast = {"c": chunking.make_executor("bid", spec, num_samples=4, num_references=2)}
  assert not plain["bid"].contrasts and contrast["c"].contrasts
  assert finished_runs.contrast_params(tmp_path, "awac_final", plain) is None  # nothing restored
  with pytest.raises(ValueError, match=r"\['c'\] contrast .* bc_final policy has nothing weaker"):
    finished_runs.contrast_params(tmp_path, "bc_final", contrast)
