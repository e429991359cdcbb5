"""BC stage: scheduled-sampling coverage, history corruption wiring, and learning on toy data."""

import cfjax  # noqa: F401
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cfjax import bc, data, history, losses, networks, normalization
from cfjax.chunking import ChunkSpec

SPEC = ChunkSpec(10, 8)
N, T, OBS, A, W = 12, 24, 6, 3, 2


def _toy_demos():
  # Each episode has a latent z (observed) and a clock; the expert's action at step t is a fixed
  # function of (z, t), so the whole chunk is predictable from the window-start observation.
  rng = np.random.default_rng(0)
  z = rng.normal(size=(N, 1, OBS - 1)).astype(np.float32)
  t = np.arange(T, dtype=np.float32)[None, :, None]
  obs = np.concatenate(
    [np.broadcast_to(z, (N, T, OBS - 1)), np.broadcast_to(t / T, (N, T, 1))], -1
  ).astype(np.float32)
  phase = z[..., :A]
  actions = np.sin(phase + 0.3 * t).astype(np.float32)
  return data.make_demo_set(
    obs,
    actions,
    np.ones((N, W), np.int32),
    np.full((N,), T, np.int32),
    np.ones((N,), bool),
    env_name="toy",
  )


@pytest.fixture(scope="module")
def policy():
  return networks.make_policy(networks.NetworkConfig(L=10, p=4, hidden_sizes=(32, 32)), OBS, A, 4)


def test_covering_positions_by_hand():
  # S = 2, p = 4: window k's history is times t-4..t-1; chunk k-1 starts at t-2, so entries
  # i = 0, 1 (t-4, t-3) are before it and i = 2, 3 (t-2, t-1) sit at its positions 0 and 1.
  pos, covered = bc.covering_positions(SPEC, 4)
  np.testing.assert_array_equal(covered, [0, 0, 1, 1])
  np.testing.assert_array_equal(pos[2:], [0, 1])
  # S = 5 (L = 10, O = 5), p = 3: times t-3..t-1 sit at positions 2, 3, 4 of chunk k-1.
  pos, covered = bc.covering_positions(ChunkSpec(10, 5), 3)
  np.testing.assert_array_equal(covered, [1, 1, 1])
  np.testing.assert_array_equal(pos, [2, 3, 4])


@pytest.mark.parametrize("alpha", [0.0, 1.0])
def test_corrupted_histories_mix_towards_prev_prediction(alpha):
  demos = _toy_demos()
  batch = data.sample_chunk_pairs(jax.random.PRNGKey(0), demos, SPEC, 4, 5)
  prev_pred = jnp.full((5, SPEC.L, A), 7.0)
  clean = history.HistoryConfig(q=0.0, sigma=0.0, alpha_max=1.0, warmup_steps=0, ramp_steps=0)
  out = jax.jit(bc.corrupted_histories, static_argnums=(3, 5))(
    jax.random.PRNGKey(1), batch, prev_pred, SPEC, alpha, clean
  )
  chex.assert_shape(out, (5, 2, 4, A))
  valid = np.asarray(batch.history_mask)[..., None]
  # Window k-1: never covered, stays the clean (masked) history.
  np.testing.assert_allclose(out[:, 0], batch.history[:, 0])
  # Window k: entries 0, 1 uncovered (clean); entries 2, 3 are (1-α) clean + α·7.
  np.testing.assert_allclose(out[:, 1, :2], batch.history[:, 1, :2])
  want = ((1 - alpha) * batch.history[:, 1, 2:] + alpha * 7.0) * valid[:, 1, 2:]
  np.testing.assert_allclose(out[:, 1, 2:], want, rtol=1e-6)


def test_bc_update_learns_and_compiles_once(policy):
  demos = _toy_demos().as_jax()
  config = bc.BCConfig(batch_size=32, updates_per_call=25, learning_rate=3e-3)
  state = bc.init_bc_state(policy, jax.random.PRNGKey(0), config)
  update = bc.make_bc_update(policy, SPEC, config)
  errors = []
  for i in range(8):
    state, metrics = update(state, demos, jax.random.PRNGKey(i))
    errors.append(float(metrics["bc/mae"]))
    assert all(np.isfinite(float(v)) for v in metrics.values())
  assert int(state.step) == 200
  assert errors[-1] < 0.5 * errors[0], errors
  assert update._cache_size() == 1  # pylint: disable=protected-access
  # The EMA actor moved toward the trained params but is not equal to them.
  ema_leaf = jax.tree_util.tree_leaves(state.ema_params)[0]
  leaf = jax.tree_util.tree_leaves(state.params)[0]
  assert not np.allclose(ema_leaf, leaf)


@pytest.mark.parametrize(
  "bad",
  [
    dict(batch_size=0),
    dict(learning_rate=0.0),
    dict(ema_decay=1.0),
    dict(lambda_prior=-1.0),
    dict(updates_per_call=0),
    dict(grad_clip=0.0),
  ],
)
def test_bc_config_rejects_bad_values(bad):
  name = next(iter(bad))
  with pytest.raises(ValueError, match=name):
    bc.BCConfig(**bad)


TERMS = ("sup/bc", "sup/cont", "seam/loss", "prior/loss")


@pytest.mark.parametrize("kind", losses.BC_KINDS)
def test_every_term_is_blind_to_an_action_dimension_s_units(kind):
  # docs/design.md §2: with the action normaliser, multiplying one action dimension of the
  # demonstrations by 100 leaves every term of L_sup and each term's gradient unchanged (the
  # same params, batch and corruption key; the normaliser is the demonstrations' own). Raw-unit
  # terms (TV, curvature, seam, squared error, history noise) would be dominated by it.
  demos = _toy_demos()
  loss_config = losses.SupervisedLossConfig(
    bc_kind=kind, bc_beta=1.0, lambda_tv=0.5, lambda_d2=0.5, lambda_b=1.0
  )
  hist = history.HistoryConfig(q=0.2, sigma=0.3, alpha_max=0.5, warmup_steps=0, ramp_steps=0)
  config = bc.BCConfig(batch_size=16, lambda_prior=1e-3, loss=loss_config, history=hist)
  key_batch, key_hist = jax.random.split(jax.random.PRNGKey(3))
  results = []
  with jax.enable_x64(True):
    for factor in (1.0, 100.0):
      actions = np.asarray(demos.actions, np.float64) * np.array([1.0, factor, 1.0])
      scaled = demos.replace(actions=actions, obs=np.asarray(demos.obs, np.float64))
      valid = np.ones(actions.shape[:2], bool)
      cfg = networks.NetworkConfig(
        L=10, p=4, hidden_sizes=(16,), **normalization.action_normalizer(actions, valid)
      )
      policy = networks.make_policy(cfg, OBS, A, 4)
      params = jax.tree_util.tree_map(
        lambda x: np.asarray(x, np.float64), policy.init(jax.random.PRNGKey(0))
      )
      batch = data.sample_chunk_pairs(key_batch, scaled.as_jax(), SPEC, 4, 16)

      def terms(params, batch=batch, policy=policy):
        _, metrics = bc.bc_loss(
          params, params, batch, key_hist, 5, policy=policy, spec=SPEC, config=config
        )
        return jnp.stack([metrics[t] for t in TERMS]), metrics

      grads, metrics = jax.jit(jax.jacrev(terms, has_aux=True))(params)
      norms = np.sqrt(
        sum(np.sum(np.square(g.reshape(len(TERMS), -1)), -1) for g in jax.tree.leaves(grads))
      )
      results.append((metrics, norms))
  (m1, g1), (m100, g100) = results
  for name in ("bc/nll", "bc/sq_err", "cont/tv_l1", "cont/curvature", "seam/sq_err") + TERMS:
    np.testing.assert_allclose(m100[name], m1[name], rtol=1e-9, err_msg=name)
  assert np.all(g1 > 0), g1
  np.testing.assert_allclose(g100, g1, rtol=1e-9, err_msg=str(TERMS))  # each term's gradient
  np.testing.assert_allclose(m100["bc/mae/1"], m1["bc/mae/1"], rtol=1e-9)
