"""Tests for cfjax.evaluation: side-by-side executors on the same held-out episodes."""

import cfjax  # noqa: F401  (XLA flags before jax)

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cfjax import chunking
from cfjax import evaluation
from cfjax import metrics
from test_rollout import ToyEnv, ToyPolicy  # tests/ is on sys.path under pytest

T, N, P_HIST = 11, 8, 3
SPEC = chunking.ChunkSpec(L=5, O=3, d=1)
PARAMS = {"scale": jnp.float32(1.0)}


@pytest.fixture(scope="module")
def env():
  return ToyEnv(horizon=T)


@pytest.fixture(scope="module")
def result(env):
  executors = {
    "blend": chunking.make_executor("blend", SPEC),
    "latest": chunking.make_executor("latest", SPEC),
    "ensemble": chunking.make_executor("temporal_ensemble", SPEC),
  }
  return evaluation.evaluate(
    env,
    ToyPolicy(SPEC.L),
    PARAMS,
    executors=executors,
    num_envs=N,
    seed=4,
    return_trajectories=True,
    measure_arl=True,
    arl_calls=4,
  )


def test_table_matches_metrics_on_the_trajectories(result, env):
  assert list(result.table) == ["blend", "latest", "ensemble"]
  for name, row in result.table.items():
    traj = result.trajectories[name]
    ex_spec = evaluation.metrics_spec(
      chunking.make_executor("temporal_ensemble" if name == "ensemble" else name, SPEC)
    )
    expected = metrics.compute(
      traj.actions, traj.chunks, ex_spec, traj.valid, traj.chunk_valid, env.control_hz
    )
    for key in metrics.METRIC_KEYS:
      np.testing.assert_allclose(row[key], float(expected[key]), rtol=1e-6, equal_nan=True)
    assert row["num_episodes"] == N
    assert set(result.spread[name]) >= set(metrics.METRIC_KEYS) | {"success"}
  # Overlapping toy chunks disagree, so every executor sees a seam.
  assert result.table["blend"]["bjump"] > 0.1
  # The ensemble queries every step: its metrics use the stride-1 spec.
  assert result.trajectories["ensemble"].chunks.shape[1] == T
  assert evaluation.metrics_spec(chunking.make_executor("temporal_ensemble", SPEC)).S == 1


def test_same_held_out_episodes_for_every_executor(result, env):
  reset_keys, _ = evaluation.eval_keys(4, N)
  stop_at = np.asarray(jax.vmap(env.reset)(reset_keys).info["stop_at"])
  success = float(np.mean(stop_at <= T))  # the toy env succeeds at stop_at
  for name, traj in result.trajectories.items():
    assert result.table[name]["success"] == pytest.approx(success)
    np.testing.assert_array_equal(traj.final_metrics["t"], np.minimum(stop_at, T))
    assert result.table[name]["final/t"] == pytest.approx(np.minimum(stop_at, T).mean())
  # Held out: not the episodes that PRNGKey(seed) split directly would give.
  direct = jax.random.split(jax.random.PRNGKey(4), N)
  assert not np.array_equal(np.asarray(direct), np.asarray(reset_keys))


def test_arl_and_markdown(result):
  # Same timed calls for every row, so ARL ratios are fixed by the action counts:
  # C = 4 calls, L = 5: blend (S = 2) 5 + 3*2 = 11 actions, ensemble (S = 1) 5 + 3 = 8.
  blend, ens = result.table["blend"]["arl"], result.table["ensemble"]["arl"]
  assert blend > 0 and np.isfinite(blend)
  assert ens / blend == pytest.approx(11 / 8)
  lines = result.markdown.splitlines()
  assert lines[0].startswith("| Executor | Success | MSD-Δa")
  assert "ARL (ms)" in lines[0] and "final/" not in result.markdown
  assert len(lines) == 2 + 3 and lines[2].startswith("| blend |")


def test_select_is_the_executor_evaluated_alone(result, env):
  # The pipeline's --awac-iters=0 path takes the BC row from the final evaluation: a row must
  # not depend on the other executors, on return_trajectories or on measure_arl.
  alone = evaluation.evaluate(
    env,
    ToyPolicy(SPEC.L),
    PARAMS,
    executors={"latest": chunking.make_executor("latest", SPEC)},
    num_envs=N,
    seed=4,
  )
  picked = evaluation.select(result, ["latest"])
  assert list(picked.table) == ["latest"] and list(picked.trajectories) == ["latest"]
  assert picked.config["executors"] == alone.config["executors"]
  row = {k: v for k, v in picked.table["latest"].items() if k != "arl"}
  assert row.keys() == alone.table["latest"].keys()
  for key, value in alone.table["latest"].items():
    np.testing.assert_allclose(row[key], value, rtol=1e-6, equal_nan=True, err_msg=key)
  assert picked.counts == alone.counts
  assert picked.markdown.splitlines()[2].startswith("| latest |")
  with pytest.raises(KeyError, match="'ema'.*blend"):
    evaluation.select(result, ["latest", "ema"])


def test_list_of_executors_and_errors(env):
  exs = [
    chunking.make_executor("blend", SPEC),
    chunking.make_executor("blend", SPEC, blend_against="plan"),
  ]
  res = evaluation.evaluate(env, ToyPolicy(SPEC.L), PARAMS, executors=exs, num_envs=2, seed=0)
  assert list(res.table) == ["blend", "blend#1"] and res.trajectories is None
  assert res.config["executors"]["blend#1"]["blend_against"] == "plan"
  with pytest.raises(ValueError, match="executors"):
    evaluation.evaluate(env, ToyPolicy(SPEC.L), PARAMS, executors="blend", num_envs=2, seed=0)
  with pytest.raises(ValueError, match="num_envs"):
    evaluation.evaluate(env, ToyPolicy(SPEC.L), PARAMS, executors=exs, num_envs=0, seed=0)


class ChainToyEnv(ToyEnv):
  """ToyEnv as a chain of 3 subtasks: one completes every 3 steps (``metrics["completed"]``)."""

  num_subtasks = 3

  def reset(self, rng):
    s = super().reset(rng)
    return s.replace(metrics={**s.metrics, "completed": jnp.zeros(())})

  def step(self, state, action):
    s = super().step(state, action)
    done_tasks = jnp.minimum(s.info["step"] // 3, self.num_subtasks).astype(jnp.float32)
    return s.replace(metrics={**s.metrics, "completed": done_tasks})


def test_chained_env_rows_have_avg_len_and_the_at_least_k_rates():
  env = ChainToyEnv(horizon=T)
  res = evaluation.evaluate(
    env,
    ToyPolicy(SPEC.L),
    PARAMS,
    executors=[chunking.make_executor("blend", SPEC)],
    num_envs=N,
    seed=4,
  )
  # Episode i ends at min(stop_at_i, T) steps and has completed min(steps // 3, 3) subtasks.
  reset_keys, _ = evaluation.eval_keys(4, N)
  steps = np.minimum(np.asarray(jax.vmap(env.reset)(reset_keys).info["stop_at"]), T)
  completed = np.minimum(steps // 3, 3)
  row = res.table["blend"]
  assert row["avg_len"] == pytest.approx(completed.mean())
  for k in (1, 2, 3):
    assert row[f"len>={k}"] == pytest.approx((completed >= k).mean())
  assert "len>=4" not in row
  assert res.ci95["blend"]["avg_len"] > 0 or np.ptp(completed) == 0
  assert "| Avg. Len | ≥1 | ≥2 | ≥3 |" in res.markdown
  # An env without subtasks gets no such columns.
  plain = evaluation.evaluate(
    ToyEnv(horizon=T),
    ToyPolicy(SPEC.L),
    PARAMS,
    executors=[chunking.make_executor("blend", SPEC)],
    num_envs=N,
    seed=4,
  )
  assert "avg_len" not in plain.table["blend"]


def test_params_that_are_not_the_policy_s_are_refused_naming_the_difference():
  from cfjax import networks  # pylint: disable=import-outside-toplevel

  env = ToyEnv()
  policy = networks.make_policy(networks.NetworkConfig(L=SPEC.L, hidden_sizes=(8,)), 3, 2, 2)
  other = networks.make_policy(networks.NetworkConfig(L=SPEC.L, hidden_sizes=(16,)), 3, 2, 2)
  blend = chunking.make_executor("blend", SPEC)
  for params, match in (
    (None, "params is None"),
    (other.init(jax.random.PRNGKey(0)), r"has shape \(.*16.*\), the policy's is \(.*8.*\)"),
    ({"scale": jnp.ones(())}, "missing"),
  ):
    with pytest.raises(ValueError, match=match):
      evaluation.evaluate(env, policy, params, executors=[blend], num_envs=2, seed=0)
