"""The C MuJoCo physics backend (envs/host_physics.py, ``physics="mujoco"``).

Checked against a plain ``mujoco.mj_step`` loop written here (the reference: the same state,
the limiter's setpoints derived by hand, the same model fields), under jit and nested vmap,
against MJX over one control step (experiments.physics_agreement), and for the faults the
env guards (a diverging state, non-finite actions) and how a run stores its backend.
"""

import cfjax  # noqa: F401  (XLA flags before jax)

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from cfjax import config as config_lib
from cfjax import run_env
from envs import host_physics
from experiments import physics_agreement

B = 4


@pytest.fixture(scope="module")
def insert():
  env = envs.make("arm_insert", physics="mujoco")
  return env, jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))


def _reference_step(env, model, d_mjx, target):
  """One control step of one env in a plain C loop: qpos, qvel after it, and site_xpos / xpos
  as MuJoCo leaves them after ``mj_step`` (computed at the last substep's start)."""
  d = mujoco.MjData(model)
  d.qpos[:] = np.asarray(d_mjx.qpos, np.float64)
  d.qvel[:] = np.asarray(d_mjx.qvel, np.float64)
  d.time = float(d_mjx.time)
  d.mocap_pos[:] = np.asarray(d_mjx.mocap_pos, np.float64)
  d.mocap_quat[:] = np.asarray(d_mjx.mocap_quat, np.float64)
  setpoint = np.asarray(d_mjx.ctrl, np.float64)
  target = np.asarray(target, np.float64)
  arm = np.asarray(env._idx.arm_ctrl)  # pylint: disable=protected-access
  max_step = env.max_joint_speed * model.opt.timestep
  for _ in range(env.n_substeps):
    # The limiter by hand: the arm's setpoints move by at most max_step, the fingers jump.
    new = target.copy()
    new[arm] = setpoint[arm] + np.clip(target[arm] - setpoint[arm], -max_step, max_step)
    setpoint = new
    d.ctrl[:] = setpoint
    mujoco.mj_step(model, d)
  return d


def test_resolve_auto_by_platform_and_refuse_unknown():
  assert host_physics.resolve("auto", "cpu") == "mujoco"
  assert host_physics.resolve("auto", "gpu") == "mjx"
  assert host_physics.resolve("auto", "tpu") == "mjx"
  assert host_physics.resolve("mjx", "cpu") == "mjx"
  assert host_physics.resolve("mujoco", "gpu") == "mujoco"
  with pytest.raises(ValueError, match=r"physics must be one of auto, mjx, mujoco, got 'bullet'"):
    envs.make("arm_reach", physics="bullet")
  with pytest.raises(ValueError, match="physics must be one of"):
    envs.config_with("arm_chain", physics=3)


def test_c_physics_off_cpu_warns_once_in_one_line(capsys):
  assert host_physics.warn_if_off_cpu("gpu")
  assert not host_physics.warn_if_off_cpu("gpu")
  assert not host_physics.warn_if_off_cpu("cpu")
  err = capsys.readouterr().err
  assert err.count("\n") == 1 and err.startswith("warning: physics=mujoco on the gpu backend")


def test_default_env_on_cpu_steps_c_mujoco():
  assert envs.make("arm_reach").backend == "mujoco"
  assert envs.make("arm_reach", physics="mjx").backend == "mjx"


def test_control_step_equals_a_plain_mj_step_loop(insert):
  env, reset, step = insert
  s = reset(jax.random.split(jax.random.PRNGKey(5), B))
  action = jax.random.uniform(jax.random.PRNGKey(6), (B, 7), minval=-1.0, maxval=1.0)
  out = step(s, action)
  model = env._host.model  # pylint: disable=protected-access
  for i in range(B):
    d_i = jax.tree.map(lambda x, i=i: x[i], s.pipeline_state)
    target = envs.common.action_to_ctrl(env._idx, model.nu, action[i])  # pylint: disable=protected-access
    ref = _reference_step(env, model, d_i, target)
    got = jax.tree.map(lambda x, i=i: np.asarray(x[i]), out.pipeline_state)
    # float32 state between control steps, float64 inside: agreement to float32 rounding.
    np.testing.assert_allclose(got.qpos, ref.qpos, atol=2e-6)
    np.testing.assert_allclose(got.qvel, ref.qvel, atol=2e-4, rtol=1e-5)
    np.testing.assert_allclose(got.time, ref.time, rtol=1e-6)
    np.testing.assert_allclose(got.site_xpos, ref.site_xpos, atol=2e-6)
    np.testing.assert_allclose(got.xpos, ref.xpos, atol=2e-6)
    np.testing.assert_allclose(got.ctrl, ref.ctrl, atol=1e-6)
  np.testing.assert_array_equal(out.info["failed"], 0.0)


def test_split_host_step_equals_the_callback_step_and_holds_no_callback(insert):
  # What the rollouts' host loop calls: two jitted halves around the C physics, which the
  # persistent compilation cache keeps (it skips programs with a host callback).
  env, reset, step = insert
  s = reset(jax.random.split(jax.random.PRNGKey(11), B))
  action = jax.random.uniform(jax.random.PRNGKey(12), (B, 7), minval=-1.0, maxval=1.0)
  split = env.host_step()
  got, want = split(s, action), step(s, action)
  np.testing.assert_array_equal(got.pipeline_state.qpos, want.pipeline_state.qpos)
  np.testing.assert_array_equal(got.pipeline_state.qvel, want.pipeline_state.qvel)
  np.testing.assert_allclose(got.obs, want.obs, atol=1e-6)
  np.testing.assert_array_equal(got.info["step"], want.info["step"])
  inputs, finish = split.halves
  ps = want.pipeline_state
  outputs = (ps.qpos, ps.qvel, ps.act, ps.time, ps.qpos)  # the host's results' shapes
  for half, operands in ((inputs, (s, action)), (finish, (s, action, outputs))):
    assert "callback" not in half.lower(*operands).as_text()
  assert "callback" in step.lower(s, action).as_text()
  assert envs.make("arm_reach", physics="mjx").host_step() is None


def test_domain_randomised_fields_reach_the_c_model():
  # Block size and friction drawn per episode: each env's C step must use its own values.
  env = envs.make("arm_insert", physics="mujoco", block_size_jitter=0.001, friction_jitter=0.5)
  s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(1), 2))
  action = jnp.zeros((2, 7))
  out = jax.jit(jax.vmap(env.step))(s, action)
  fields = jax.vmap(env._model_fields)(s.info)  # pylint: disable=protected-access
  assert set(fields) == {"geom_size", "geom_rbound", "pair_friction"}
  assert not np.allclose(fields["pair_friction"][0], fields["pair_friction"][1])
  for i in range(2):
    model = host_physics._copy_model(env._host.model)  # pylint: disable=protected-access
    for name, value in fields.items():
      getattr(model, name)[...] = np.asarray(value[i], np.float64)
    d_i = jax.tree.map(lambda x, i=i: x[i], s.pipeline_state)
    target = envs.common.action_to_ctrl(env._idx, model.nu, action[i])  # pylint: disable=protected-access
    ref = _reference_step(env, model, d_i, target)
    np.testing.assert_allclose(out.pipeline_state.qpos[i], ref.qpos, atol=2e-6)


def test_unbatched_jit_and_nested_vmap_match_the_batch(insert):
  env, reset, step = insert
  s = reset(jax.random.split(jax.random.PRNGKey(2), B))
  action = jax.random.uniform(jax.random.PRNGKey(3), (B, 7), minval=-1.0, maxval=1.0)
  flat = step(s, action)
  one = jax.jit(env.step)(jax.tree.map(lambda x: x[1], s), action[1])
  np.testing.assert_array_equal(one.pipeline_state.qpos, flat.pipeline_state.qpos[1])
  # qpos comes from C MuJoCo, bit for bit; the observation from XLA's kinematics, which the
  # batched and unbatched programs round differently.
  np.testing.assert_allclose(one.obs, flat.obs[1], atol=1e-6)
  split = lambda x: x.reshape((2, B // 2) + x.shape[1:])
  nested = jax.jit(jax.vmap(jax.vmap(env.step)))(jax.tree.map(split, s), split(action))
  np.testing.assert_array_equal(
    nested.pipeline_state.qpos.reshape(flat.pipeline_state.qpos.shape), flat.pipeline_state.qpos
  )


def test_step_is_a_function_of_the_state_so_a_saved_env_resumes_exactly(insert):
  env, reset, step = insert
  s = reset(jax.random.split(jax.random.PRNGKey(8), B))
  actions = jax.random.uniform(jax.random.PRNGKey(9), (3, B, 7), minval=-1.0, maxval=1.0)
  s1 = step(s, actions[0])
  saved = jax.tree.map(np.asarray, s1)  # as a checkpoint holds it
  continued = step(step(s1, actions[1]), actions[2])
  resumed = step(step(jax.tree.map(jnp.asarray, saved), actions[1]), actions[2])
  np.testing.assert_array_equal(continued.pipeline_state.qpos, resumed.pipeline_state.qpos)
  np.testing.assert_array_equal(continued.pipeline_state.qvel, resumed.pipeline_state.qvel)
  np.testing.assert_array_equal(continued.obs, resumed.obs)
  np.testing.assert_array_equal(s1.pipeline_state.qacc_warmstart, 0.0)


def test_diverging_physics_is_not_reset_but_marked_failed(insert):
  env, reset, step = insert
  s = reset(jax.random.split(jax.random.PRNGKey(4), B))
  # Episode 0's state is already broken (a NaN velocity): C MuJoCo's automatic reset would
  # put it back to qpos0 silently; with it disabled the NaN comes back and the guard keeps
  # the pre-step state and fails the episode. The others step on.
  qvel = s.pipeline_state.qvel.at[0, 3].set(jnp.nan)
  s = s.replace(pipeline_state=s.pipeline_state.replace(qvel=qvel))
  out = step(s, jnp.zeros((B, 7)))
  np.testing.assert_array_equal(out.info["failed"], [1.0, 0.0, 0.0, 0.0])
  np.testing.assert_array_equal(out.pipeline_state.qpos[0], s.pipeline_state.qpos[0])
  assert not np.allclose(out.pipeline_state.qpos[1], s.pipeline_state.qpos[1])
  assert np.isfinite(np.asarray(out.pipeline_state.qpos)).all()


def test_host_physics_refuses_fields_it_cannot_vary(insert):
  env, reset, _ = insert
  d = jax.tree.map(lambda x: x[0], reset(jax.random.split(jax.random.PRNGKey(0), B)).pipeline_state)
  controls = jnp.zeros((env.n_substeps, env.mj_model.nu))
  with pytest.raises(ValueError, match=r"cannot vary \['body_mass'\]"):
    env._host.advance(d, controls, {"body_mass": jnp.ones(3)})  # pylint: disable=protected-access


# Bounds on the 99th percentile of one control step's disagreement with MJX from the same
# states (8 episodes along the expert's trajectories, 80 steps). docs/envs.md ("Physics
# backends") has the measured distribution; contacts are where the two differ, and random
# actions (the arm striking the block) make the most of it.
AGREEMENT = {
  "expert": {"arm_qpos": 1e-3, "finger_qpos": 2e-3, "body_pos": 5e-3},
  "random": {"arm_qpos": 2e-2, "finger_qpos": 2e-2},
}


def test_backends_agree_over_one_control_step():
  result = physics_agreement.measure("arm_insert", num_envs=8, steps=80, seed=1)
  assert result["expert_success_mjx"] > 0.5
  for kind, bounds in AGREEMENT.items():
    for quantity, bound in bounds.items():
      p99 = result["differences"][kind][quantity]["p99"]
      assert p99 < bound, f"{kind} {quantity}: p99 {p99:.2e} >= {bound}"


def test_a_run_stores_its_resolved_physics():
  c = config_lib.resolve("smoke", env="arm_reach", env_options="obs_noise=0.01")
  assert run_env.with_resolved_physics(c, "cpu").env_options == ("obs_noise=0.01,physics=mujoco")
  assert run_env.with_resolved_physics(c, "gpu").env_options == "obs_noise=0.01,physics=mjx"
  named = config_lib.resolve("smoke", env="arm_reach", env_options="physics=mjx,obs_noise=0.01")
  assert run_env.with_resolved_physics(named, "cpu").env_options == ("obs_noise=0.01,physics=mjx")
  # A config.json from before the C backend existed stepped MJX.
  old = config_lib.resolve("smoke", env="arm_reach", env_options="")
  assert run_env.with_stored_physics(old).env_options == "physics=mjx"
  assert run_env.with_stored_physics(named) == named


def test_throughput_benchmark_s_engines_step_the_same_physics(insert):
  """experiments.bench_env_throughput times every engine on the same actions from the same
  resets, so its raw ``mujoco.rollout`` engine must step what the env's callback steps."""
  from experiments import bench_env_throughput as bench

  env, reset, step = insert
  actions = bench.draw_actions(env, 3, B, "random")
  state = reset(bench.reset_keys(B))
  for a in actions:
    state = step(state, jnp.asarray(a))
  with mujoco.rollout.Rollout(nthread=1) as pool:
    raw = bench.RawRollout(env, B, pool, 1).run(bench._controls(env, actions))
  nq = env.mj_model.nq
  ps = state.pipeline_state
  np.testing.assert_allclose(raw[:, 0], np.asarray(ps.time), atol=1e-6)
  np.testing.assert_allclose(raw[:, 1 : 1 + nq], np.asarray(ps.qpos), atol=1e-4)
