"""AWAC stage: episode layout, decision-state histories, replay ring, samplers, one update."""

import dataclasses

import cfjax  # noqa: F401
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cfjax import awac, data, networks, rl_losses
from cfjax.chunking import ChunkSpec
from cfjax.data import replay as replay_lib
from cfjax import critics as critics_lib

SPEC = ChunkSpec(4, 2)  # S = 2
T, OBS, A = 8, 3, 2


def _episodes(num=3, lengths=(8, 5, 3), success=(True, False, True)):
  # a_t = (t, 10 n) and o_t = (t, n, 0) identify every entry's time and episode.
  t = np.arange(T, dtype=np.float32)
  n = np.arange(num, dtype=np.float32)
  actions = np.stack(np.broadcast_arrays(t[None, :], 10 * n[:, None]), -1).astype(np.float32)
  obs = np.stack(np.broadcast_arrays(t[None, :], n[:, None], 0 * t[None, :]), -1)
  length = np.asarray(lengths, np.int32)
  valid = (np.arange(T)[None] < length[:, None])[..., None]
  final = np.stack([length.astype(np.float32), n, 0 * n], -1)
  demos = data.make_demo_set(
    (obs * valid).astype(np.float32),
    (actions * valid).astype(np.float32),
    np.ones((num, 1), np.int32),
    length,
    np.asarray(success),
    final_obs=final.astype(np.float32),
    env_name="toy",
  )
  return replay_lib.episodes_from_demos(demos)


def test_episodes_from_demos_rewards_and_final_obs():
  ep = _episodes()
  # Reward 1 and terminal on the last valid step of the successful episodes 0 and 2 only.
  np.testing.assert_array_equal(ep.rewards[0], [0, 0, 0, 0, 0, 0, 0, 1])
  np.testing.assert_array_equal(ep.rewards[1], np.zeros(T))
  np.testing.assert_array_equal(ep.rewards[2], [0, 0, 1, 0, 0, 0, 0, 0])
  np.testing.assert_array_equal(ep.terminal, ep.rewards)
  # o_{length} is the final observation: (length, n, 0).
  np.testing.assert_array_equal(ep.obs[1, 5], [5, 1, 0])
  np.testing.assert_array_equal(ep.obs[0, 8], [8, 0, 0])


def test_chunk_history_by_hand():
  actions = jnp.arange(1.0, 9.0)[:, None]  # a_t = t + 1
  hist, mask = replay_lib.chunk_history(actions, jnp.asarray(2), 4)
  # times -2, -1 (padding), 0, 1 -> values 0, 0, 1, 2
  np.testing.assert_array_equal(hist[:, 0], [0, 0, 1, 2])
  np.testing.assert_array_equal(mask, [0, 0, 1, 1])


def test_transition_decision_states():
  ep = _episodes()
  tr = jax.jit(replay_lib._transition, static_argnums=(3, 4))(ep, 0, 5, SPEC, 3)  # pylint: disable=protected-access
  # t = 5 belongs to chunk t_k = 4 (position 1); its history is a_1..a_3.
  assert int(tr.position) == 1
  np.testing.assert_array_equal(tr.history[:, 0], [1, 2, 3])
  np.testing.assert_array_equal(tr.obs, [5, 0, 0])
  # s_{t+1} at t = 6 starts chunk t_k = 6: history a_3..a_5.
  np.testing.assert_array_equal(tr.next_history[:, 0], [3, 4, 5])
  np.testing.assert_array_equal(tr.next_obs, [6, 0, 0])
  assert float(tr.mask) == 1.0


def test_samplers_stay_inside_valid_steps():
  ep = _episodes()
  tr = jax.jit(replay_lib.sample_transitions, static_argnums=(3, 4, 5))(
    jax.random.PRNGKey(0), ep, 3, 256, SPEC, 2
  )
  n = np.asarray(tr.obs[:, 1]).astype(int)
  t = np.asarray(tr.obs[:, 0]).astype(int)
  assert np.all(t < np.asarray(ep.length)[n])
  assert np.all(np.asarray(tr.mask) == 1)
  # Only the first `count` episodes are drawn.
  tr2 = replay_lib.sample_transitions(jax.random.PRNGKey(1), ep, 1, 64, SPEC, 2)
  assert np.all(np.asarray(tr2.obs[:, 1]) == 0)
  batch, steps = jax.jit(replay_lib.sample_chunk_windows, static_argnums=(3, 4, 5))(
    jax.random.PRNGKey(2), ep, 3, 256, SPEC, 2
  )
  t_k = np.asarray(batch.obs[:, 1, 0]).astype(int)
  n = np.asarray(batch.obs[:, 1, 1]).astype(int)
  assert np.all(t_k % SPEC.S == 0) and np.all(t_k >= SPEC.S)
  assert np.all(t_k < np.asarray(ep.length)[n])
  # Window k-1 starts S earlier; the step observations run o_{t_k} .. o_{t_k+L-1}.
  np.testing.assert_array_equal(batch.obs[:, 0, 0], t_k - SPEC.S)
  t_step = t_k[:, None] + np.arange(SPEC.L)[None]
  inside = t_step < np.asarray(ep.length)[n][:, None]
  np.testing.assert_array_equal(steps.mask, inside)
  np.testing.assert_array_equal(np.asarray(steps.obs[:, :, 0])[inside], t_step[inside])
  # Each step sits at its own position inside the chunk that committed it: j mod S.
  np.testing.assert_array_equal(steps.position, np.tile(np.arange(SPEC.L) % SPEC.S, (256, 1)))


def test_window_transitions_are_the_critics_transitions():
  # Every step of window k is the transition critic_loss trains on: same decision state
  # (o_t, the history of the chunk that committed t, its position there), same action.
  ep = _episodes()
  steps = replay_lib.window_transitions(ep, 0, 2, SPEC, 3)
  for j in range(SPEC.L):
    one = replay_lib._transition(ep, 0, jnp.asarray(2 + j), SPEC, 3)  # pylint: disable=protected-access
    for name in ("obs", "history", "history_mask", "position", "action", "next_obs", "mask"):
      np.testing.assert_array_equal(getattr(steps, name)[j], getattr(one, name), err_msg=name)


class _ProbeCritics:
  """Q = position + 100 * (the newest history entry's action[0]), V = 0: the advantage then
  shows which position and history the actor loss asks the critic about."""

  class q:  # noqa: N801
    @staticmethod
    def apply(params, obs, history, history_mask, instruction, action, position):
      value = position.astype(jnp.float32) + 100.0 * history[:, -1, 0]
      return jnp.stack([value, value + 1.0], -1)  # twin heads; the min is the first

  class v:  # noqa: N801
    @staticmethod
    def apply(params, obs, history, history_mask, instruction):
      return jnp.zeros(obs.shape[0])


def test_actor_advantages_are_read_at_the_critics_inputs():
  # Toy data: a_t = (t, 10 n), so the newest history entry of the chunk that committed step t
  # (t_k' = S floor(t / S)) is a_{t_k' - 1}[0] = t_k' - 1 (0 when t_k' = 0, masked padding).
  # The critic is trained at (o_t, h_{k'}, t - t_k'), so A(t) = (t - t_k') + 100 (t_k' - 1).
  # (Reading it at window position j with window k's history would give j + 100 (t_k - 1).)
  ep = _episodes()
  net = networks.NetworkConfig(L=SPEC.L, p=2, hidden_sizes=(16,))
  policy = networks.make_policy(net, OBS, A, 2)
  params = policy.init(jax.random.PRNGKey(0))
  batch, steps = replay_lib.sample_chunk_windows(
    jax.random.PRNGKey(3), ep, ep.capacity, 64, SPEC, 2
  )
  adv = awac.advantages({"v": None}, None, steps, critics=_ProbeCritics)
  t_k = np.asarray(batch.obs[:, 1, 0]).astype(int)
  t = t_k[:, None] + np.arange(SPEC.L)[None]
  t_commit = SPEC.S * (t // SPEC.S)
  expected = (t - t_commit) + 100.0 * (t_commit - 1)
  mask = np.asarray(steps.mask) > 0
  np.testing.assert_allclose(np.asarray(adv)[mask], expected[mask])
  # Through the actor loss: its adv_mean is the masked mean of those values.
  config = awac.AWACConfig(lambda_prior=0.0)
  _, metrics = jax.jit(
    lambda b, st: awac.actor_loss(
      params,
      params,
      {"v": None},
      None,
      b,
      st,
      policy=policy,
      critics=_ProbeCritics,
      spec=SPEC,
      config=config,
    )
  )(batch, steps)
  exec_mask = np.asarray(batch.target_mask[:, 1]) > 0
  np.testing.assert_allclose(float(metrics["awac/adv_mean"]), expected[exec_mask].mean(), rtol=1e-5)


def test_replay_ring_wraps():
  ep = _episodes()
  replay = replay_lib.init_replay(4, ep)
  replay = replay_lib.add_episodes(replay, ep)  # slots 0, 1, 2
  replay = replay_lib.add_episodes(replay, ep)  # slots 3, 0, 1
  assert int(replay.count) == 4 and int(replay.cursor) == 2
  np.testing.assert_array_equal(replay.episodes.length, [5, 3, 3, 8])
  with pytest.raises(ValueError, match="capacity"):
    replay_lib.init_replay(0, ep)


def test_awac_update_runs_and_improves_critic():
  ep = _episodes()
  config_net = networks.NetworkConfig(L=SPEC.L, p=2, hidden_sizes=(32, 32))
  policy = networks.make_policy(config_net, OBS, A, 2)
  critics = critics_lib.make_critics(config_net, OBS, A, 2)
  config = awac.AWACConfig(batch_size=32, updates_per_call=30, critic_lr=3e-3)
  state = awac.init_awac_state(
    critics, policy.init(jax.random.PRNGKey(0)), jax.random.PRNGKey(1), config
  )
  replay = replay_lib.add_episodes(replay_lib.init_replay(8, ep), ep)
  update = awac.make_awac_update(policy, critics, SPEC, config)
  q_losses = []
  for i in range(4):
    state, metrics = update(state, ep, replay, jax.random.PRNGKey(i))
    assert all(np.isfinite(float(v)) for v in metrics.values()), metrics
    assert 1.0 <= float(metrics["awac/weight_mean"]) <= config.loss.w_max
    q_losses.append(float(metrics["critic/q_loss"]))
  assert int(state.step) == 120
  assert q_losses[-1] < q_losses[0], q_losses


@pytest.mark.parametrize(
  "bad", [dict(batch_size=0), dict(polyak=0.0), dict(demo_fraction=1.5), dict(actor_lr=-1.0)]
)
def test_awac_config_rejects_bad_values(bad):
  with pytest.raises(ValueError, match=next(iter(bad))):
    awac.AWACConfig(**bad)


def test_log_std_floor_is_the_clamped_policy():
  # With log_std_floor = f and an action normaliser of scale s, the actor loss equals the
  # plain loss of a policy whose log-std is max(log_std, f + log s) per action dim.
  ep = _episodes()
  net = networks.NetworkConfig(
    L=SPEC.L, p=2, hidden_sizes=(16,), action_shift=(0.0, 1.0), action_scale=(0.5, 2.0)
  )
  policy = networks.make_policy(net, OBS, A, 2)
  critics = critics_lib.make_critics(net, OBS, A, 2)
  params = policy.init(jax.random.PRNGKey(0))
  cparams = critics.init(jax.random.PRNGKey(1))
  batch, steps = replay_lib.sample_chunk_windows(jax.random.PRNGKey(2), ep, ep.capacity, 8, SPEC, 2)
  floor = -1.0 + np.log(np.array([0.5, 2.0], np.float32))

  class Clamped:
    config = policy.config

    @staticmethod
    def apply(*args):
      mean, log_std = policy.apply(*args)
      return mean, jnp.maximum(log_std, floor)

  kw = dict(critics=critics, spec=SPEC)
  floored, m_floored = awac.actor_loss(
    params,
    params,
    cparams,
    cparams["q"],
    batch,
    steps,
    policy=policy,
    config=awac.AWACConfig(log_std_floor=-1.0),
    **kw,
  )
  clamped, _ = awac.actor_loss(
    params,
    params,
    cparams,
    cparams["q"],
    batch,
    steps,
    policy=Clamped(),
    config=awac.AWACConfig(),
    **kw,
  )
  np.testing.assert_allclose(floored, clamped, rtol=1e-5)
  # The raw policy's log-std sits below the floor somewhere, so the floor changes the loss.
  raw, _ = awac.actor_loss(
    params,
    params,
    cparams,
    cparams["q"],
    batch,
    steps,
    policy=policy,
    config=awac.AWACConfig(),
    **kw,
  )
  assert np.isfinite(float(m_floored["awac/loss"]))
  assert not np.isclose(float(raw), float(floored))


def test_likelihood_positions_chunk_adds_the_later_positions():
  # With unit weights (huge τ) and no other terms, "chunk" minus "committed" is the Gaussian
  # NLL, written out here, of the executed actions at positions S..L-1 of window k.
  ep = _episodes()
  net = networks.NetworkConfig(L=SPEC.L, p=2, hidden_sizes=(16,))
  policy = networks.make_policy(net, OBS, A, 2)
  critics = critics_lib.make_critics(net, OBS, A, 2)
  params = policy.init(jax.random.PRNGKey(0))
  cparams = critics.init(jax.random.PRNGKey(1))
  batch, steps = replay_lib.sample_chunk_windows(jax.random.PRNGKey(2), ep, ep.capacity, 8, SPEC, 2)
  loss_cfg = rl_losses.AWACLossConfig(
    temperature=1e9, lambda_tv=0.0, lambda_d2=0.0, lambda_b=0.0, beta_kl=0.0, lambda_h=0.0
  )

  def loss(positions):
    config = awac.AWACConfig(likelihood_positions=positions, lambda_prior=0.0, loss=loss_cfg)
    return float(
      awac.actor_loss(
        params,
        params,
        cparams,
        cparams["q"],
        batch,
        steps,
        policy=policy,
        critics=critics,
        spec=SPEC,
        config=config,
      )[0]
    )

  mean, log_std = policy.apply(
    params, batch.obs[:, 1], batch.history[:, 1], batch.history_mask[:, 1], batch.instruction[:, 1]
  )
  z = (np.asarray(batch.target[:, 1]) - np.asarray(mean)) / np.exp(np.asarray(log_std))
  nll = np.sum(0.5 * z**2 + np.asarray(log_std) + 0.5 * np.log(2 * np.pi), axis=-1)  # [B, L]
  later = np.asarray(batch.target_mask[:, 1]) * (np.arange(SPEC.L) >= SPEC.S)[None]
  assert later.sum() > 0
  np.testing.assert_allclose(
    loss("chunk") - loss("committed"), np.mean(np.sum(nll * later, 1)), rtol=1e-4
  )
  with pytest.raises(ValueError, match="likelihood_positions"):
    awac.AWACConfig(likelihood_positions="first")


def test_advantages_without_history():
  # p = 0: the transitions carry [B, L, 0, A] histories; the flattening must not infer sizes.
  ep = _episodes()
  net = networks.NetworkConfig(L=SPEC.L, p=0, hidden_sizes=(8,))
  critics = critics_lib.make_critics(net, OBS, A, 2)
  _, steps = replay_lib.sample_chunk_windows(jax.random.PRNGKey(0), ep, ep.capacity, 5, SPEC, 0)
  cparams = critics.init(jax.random.PRNGKey(1))
  adv = awac.advantages(cparams, cparams["q"], steps, critics=critics)
  assert adv.shape == (5, SPEC.L) and np.all(np.isfinite(np.asarray(adv)))


def test_a_flow_head_s_actor_loss_is_the_gaussian_terms_on_its_denoiser_at_one_noised_input():
  # A clean-output flow head: the actor loss reads heads.chunk_gaussian, its denoiser's
  # (ĉ, log σ) at x_t of each executed window (one (ε, t) per window from the key, the same
  # for π and π_old), and from there AWAC's Gaussian terms unchanged, by hand.
  from cfjax import flow, heads, normalization

  ep = _episodes()
  net = networks.NetworkConfig(
    L=SPEC.L, p=2, hidden_sizes=(16,), head="flow", flow_steps=2, flow_time_zero=0.0
  )  # t ~ U[0, 1] by hand below; the zero-time share's pairs: test_flow_head
  policy = heads.make_policy(net, OBS, A, 2)
  params = policy.init(jax.random.PRNGKey(0))
  old = jax.tree_util.tree_map(lambda x: x * 1.1, params)
  batch, steps = replay_lib.sample_chunk_windows(jax.random.PRNGKey(3), ep, ep.capacity, 8, SPEC, 2)
  config = awac.AWACConfig(lambda_prior=0.0)
  key = jax.random.PRNGKey(5)

  def loss_of(prm, old_prm, k):
    return awac.actor_loss(
      prm,
      old_prm,
      {"v": None},
      None,
      batch,
      steps,
      policy=policy,
      critics=_ProbeCritics,
      spec=SPEC,
      config=config,
      key=k,
    )

  loss, metrics = jax.jit(loss_of)(params, old, key)
  key_k, key_prev = jax.random.split(key)
  state = lambda w: (
    batch.obs[:, w],
    batch.history[:, w],
    batch.history_mask[:, w],  # noqa: E731
    batch.instruction[:, w],
  )
  mean, log_std = heads.chunk_gaussian(policy, params, *state(1), batch.target[:, 1], key_k)
  prev, _ = heads.chunk_gaussian(policy, params, *state(0), batch.target[:, 0], key_prev)
  mean_old, log_std_old = heads.chunk_gaussian(policy, old, *state(1), batch.target[:, 1], key_k)
  # chunk_gaussian is the denoiser at x_t = (1 - t) ε + t z, by hand.
  k_noise, k_time = jax.random.split(key_k)
  z = policy.normalized_chunk(batch.obs[:, 1], batch.target[:, 1])
  t = jax.random.uniform(k_time, (8,))
  x_t = (1 - t[:, None, None]) * jax.random.normal(k_noise, z.shape) + t[:, None, None] * z
  clean, _ = policy.denoise(params, *state(1), x_t, t)
  np.testing.assert_allclose(mean, policy.raw_chunk(batch.obs[:, 1], clean), rtol=1e-5)
  # With π0's beta flow times (cfjax.flow.sample_times) the same key gives t = s (1 - u).
  beta = heads.make_policy(dataclasses.replace(net, flow_time_dist="beta"), OBS, A, 2)
  t_beta = 0.999 * (1 - jax.random.beta(k_time, 1.5, 1.0, (8,)))
  x_beta = flow.interpolate(jax.random.normal(k_noise, z.shape), z, t_beta)
  clean_beta, _ = beta.denoise(params, *state(1), x_beta, t_beta)
  mean_beta, _ = heads.chunk_gaussian(beta, params, *state(1), batch.target[:, 1], key_k)
  np.testing.assert_allclose(mean_beta, beta.raw_chunk(batch.obs[:, 1], clean_beta), rtol=1e-5)
  norm = lambda x: normalization.normalized_actions(net, x)  # noqa: E731
  adv = awac.advantages({"v": None}, None, steps, critics=_ProbeCritics)
  chunk_mask = batch.target_mask[:, 1]
  seam_mask = chunk_mask * jnp.concatenate(
    [batch.target_mask[:, 0, SPEC.S :], jnp.zeros((8, SPEC.S))], axis=1
  )
  by_hand, _ = rl_losses.awac_policy_loss_batch(
    norm(mean),
    normalization.normalized_log_std(net, log_std),
    norm(batch.target[:, 1]),
    adv,
    chunk_mask,
    chunk_mask,
    norm(prev),
    seam_mask,
    norm(mean_old),
    normalization.normalized_log_std(net, log_std_old),
    SPEC,
    config.loss,
  )
  assert float(loss) == pytest.approx(float(by_hand), rel=1e-5)
  assert float(metrics["awac/kl"]) > 0
  # π = π_old at one (ε, t): the KL is 0; another key moves the loss; no key is refused.
  _, same = loss_of(params, params, key)
  assert float(same["awac/kl"]) == pytest.approx(0.0, abs=1e-6)
  assert float(loss_of(params, old, jax.random.PRNGKey(6))[0]) != pytest.approx(float(loss))
  with pytest.raises(ValueError, match="actor_loss of a flow head needs a key"):
    loss_of(params, old, None)
  velocity = heads.make_policy(dataclasses.replace(net, flow_output="velocity"), OBS, A, 2)
  with pytest.raises(ValueError, match="needs flow_output='clean', got 'velocity'"):
    heads.chunk_gaussian(velocity, velocity.init(key), *state(1), batch.target[:, 1], key)
