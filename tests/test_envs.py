"""Tests of the MJX environments (envs/): registry, interface, shapes, finiteness, policies.

Compiles are the cost here (MJX on a 2-core CPU), so every env's batched reset/step is
compiled once per module (``compiled`` fixture) and reused; batches are tiny.
"""

import os
import subprocess
import sys

import cfjax  # noqa: F401  (XLA flags before jax)

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import common

from brax.envs import base as brax_base
from brax.envs.wrappers import training as brax_training

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
B = 8  # same batch as tests/test_experts.py, so the compiled step is shared via the cache
ENV_NAMES = ("arm_reach", "arm_insert")


class Compiled:
  """One env with its jitted batched reset/step (compiled once per module)."""

  def __init__(self, name):
    self.name = name
    self.env = envs.make(name)
    self.reset = jax.jit(jax.vmap(self.env.reset))
    self.step = jax.jit(jax.vmap(self.env.step))
    self.keys = jax.random.split(jax.random.PRNGKey(0), B)
    self.state0 = self.reset(self.keys)


_COMPILED = {}


def _get(name):
  if name not in _COMPILED:
    _COMPILED[name] = Compiled(name)
  return _COMPILED[name]


@pytest.fixture(scope="module", params=ENV_NAMES)
def compiled(request):
  return _get(request.param)


@pytest.fixture(scope="module")
def reach():
  return _get("arm_reach")


def _finite(tree):
  return all(
    bool(jnp.all(jnp.isfinite(x)))
    for x in jax.tree.leaves(tree)
    if jnp.issubdtype(x.dtype, jnp.floating)
  )


# ----------------------------------------------------------------------------- registry


def test_import_is_silent_and_sets_the_cpu_flag():
  code = "import envs, os; assert 'xla_cpu_use_fusion_emitters' in os.environ['XLA_FLAGS']"
  out = subprocess.run(
    [sys.executable, "-c", code],
    cwd=ROOT,
    capture_output=True,
    text=True,
    env={k: v for k, v in os.environ.items() if k != "XLA_FLAGS"},
    check=True,
  )
  assert out.stdout == "" and out.stderr == "", (out.stdout, out.stderr)


def test_registry_lists_envs():
  assert envs.registered() == ("arm_chain", "arm_insert", "arm_reach")


def test_registry_unknown_name_lists_what_exists():
  with pytest.raises(ValueError, match=r"unknown env 'arm_fly'.*arm_insert, arm_reach"):
    envs.make("arm_fly")


def test_registry_unknown_override_lists_fields():
  with pytest.raises(ValueError, match=r"unknown override.*'colour'.*allowed:.*horizon"):
    envs.make("arm_reach", colour="red")


@pytest.mark.parametrize(
  "overrides, match",
  [
    ({"horizon": 0}, "horizon must be an int >= 1"),
    ({"timestep": 0.03}, "whole number of substeps"),
    ({"obs_noise": -0.1}, "obs_noise must be a finite number >= 0"),
    ({"target_low": (0.6, 0.0, 0.1)}, "target_low"),
  ],
)
def test_registry_invalid_values(overrides, match):
  with pytest.raises(ValueError, match=match):
    envs.make("arm_reach", **overrides)


def test_insert_invalid_values():
  with pytest.raises(ValueError, match="block_size_jitter"):
    envs.make("arm_insert", block_size_jitter=0.01)
  with pytest.raises(ValueError, match="fixture_clearance"):
    envs.make("arm_insert", fixture_clearance=0.0)


def test_tokenize_roundtrip_and_errors():
  ids = envs.tokenize("insert the block into the red fixture")
  # vocab: <pad>=0 insert=1 the=2 block=3 into=4 red=5 ... fixture=8
  np.testing.assert_array_equal(ids, [1, 2, 3, 4, 2, 5, 8, 0])
  assert envs.detokenize(ids) == "insert the block into the red fixture"
  with pytest.raises(ValueError, match="not in the vocabulary"):
    envs.tokenize("insert the banana")


# ----------------------------------------------------------------------------- pure helpers


class ActionMappingTest(chex.TestCase):
  @chex.variants(with_jit=True, without_jit=True)
  def test_action_to_ctrl_hand_values(self):
    env = envs.make("arm_reach")
    idx, nu = env._idx, env.mj_model.nu  # pylint: disable=protected-access
    fn = self.variant(lambda a: common.action_to_ctrl(idx, nu, a))
    # base_yaw range [-2.6, 2.6]: a = 0.5 -> -2.6 + 1.5 * 0.5 * 5.2 = 1.3; a = -1 -> -2.6.
    # shoulder range [-1.8, 1.8]: a = 2 (clipped to 1) -> 1.8; a = 0 -> 0.
    # gripper: -1 -> 0.04 * 0.5 * 2 = 0.04 (open); +1 -> 0 (closed); 0 -> 0.02.
    ctrl = fn(jnp.array([0.5, 2.0, 0.0, -1.0, 0.0, 0.0, -1.0]))
    np.testing.assert_allclose(ctrl, [1.3, 1.8, 0.0, -2.6, 0.0, 0.0, 0.04, 0.04], atol=1e-6)
    ctrl = fn(jnp.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]))
    np.testing.assert_allclose(ctrl[6:], [0.0, 0.0], atol=1e-7)
    ctrl = fn(jnp.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(ctrl[6:], [0.02, 0.02], atol=1e-7)


# ----------------------------------------------------------------------------- interface


def test_interface(compiled):
  env = compiled.env
  assert isinstance(env, brax_base.Env)
  assert env.backend == "mujoco"  # physics="auto" on a CPU
  assert env.action_size == 7
  assert env.control_hz == 10.0
  assert env.instruction_length == envs.INSTRUCTION_LENGTH == 8
  assert env.vocab == envs.VOCAB[: common.BASE_VOCAB_SIZE]
  assert 50 <= env.horizon <= 100
  # timestep x substeps = one 10 Hz control period.
  assert env.mj_model.opt.timestep * env.n_substeps == pytest.approx(0.1)
  s = compiled.state0
  chex.assert_shape(s.obs, (B, env.observation_size))
  chex.assert_shape([s.reward, s.done, s.info["success"], s.info["step"]], [(B,)] * 4)
  chex.assert_shape(s.info["instruction"], (B, env.instruction_length))
  assert s.info["instruction"].dtype == jnp.int32
  assert s.info["step"].dtype == jnp.int32
  assert int(jnp.max(s.info["instruction"])) < len(env.vocab)
  np.testing.assert_array_equal(s.done, 0.0)
  np.testing.assert_array_equal(s.info["success"], 0.0)
  np.testing.assert_array_equal(s.info["step"], 0)
  assert set(s.metrics) >= {"success"}
  assert _finite(s.obs)


def test_reset_jit_unbatched_matches_vmap(reach):
  # Unbatched jit on arm_reach only (arm_insert's reset is the same code path; its compile
  # would cost another ~15 s on this CPU).
  s1 = jax.jit(reach.env.reset)(reach.keys[1])
  chex.assert_shape(s1.obs, (reach.env.observation_size,))
  np.testing.assert_allclose(s1.obs, reach.state0.obs[1], atol=1e-5)
  np.testing.assert_array_equal(s1.info["instruction"], reach.state0.info["instruction"][1])


def test_random_steps_stay_finite(compiled):
  env = compiled.env
  s = compiled.state0
  key = jax.random.PRNGKey(1)
  for t in range(200):
    key, k = jax.random.split(key)
    # Beyond [-1, 1] on purpose: the env clips.
    s = compiled.step(s, jax.random.uniform(k, (B, env.action_size), minval=-1.5, maxval=1.5))
    if t == env.horizon - 1:
      np.testing.assert_array_equal(s.done, 1.0)  # done at the horizon at the latest
  assert _finite(s.obs) and _finite(s.pipeline_state.qpos) and _finite(s.pipeline_state.qvel)
  np.testing.assert_array_equal(s.info["step"], 200)
  np.testing.assert_array_equal(s.info["failed"], 0.0)
  assert _finite(s.metrics)


# Physical bounds under any action sequence: the joint setpoints are rate limited to
# max_joint_speed (pi rad/s), so the links move at about that speed at most (servo overshoot
# measured at < 1%), and nothing the arm hits is flung or spun up. Before the limit, uniform
# random targets swung the links at up to 51 rad/s, spun the block past 100 rad/s in 13 of 64
# episodes and diverged MJX in 4 of 64 within 1,000 steps (docs/envs.md).
MAX_LINK_SPEED_FACTOR = 1.25
MAX_BLOCK_SPIN = 50.0  # rad/s
RANDOM_STEPS = 1000


def test_random_actions_stay_physical_for_1000_steps(compiled):
  env = compiled.env
  # Fresh seeds (not the other tests' resets); stepping on past done, as a rollout does.
  s = compiled.reset(jax.random.split(jax.random.PRNGKey(2024), B))
  key = jax.random.PRNGKey(7)
  arm_dof = np.asarray(env._idx.arm_dof)  # pylint: disable=protected-access
  block_dof = getattr(env, "_block_dof", None)
  link_speed = np.zeros(B)
  block_spin = np.zeros(B)
  for _ in range(RANDOM_STEPS):
    key, k_act = jax.random.split(key)
    # A new uniform target every step, beyond the clip range (the worst case for the arm).
    action = jax.random.uniform(k_act, (B, env.action_size), minval=-1.5, maxval=1.5)
    s = compiled.step(s, action)
    qvel = np.asarray(s.pipeline_state.qvel)
    link_speed = np.maximum(link_speed, np.abs(qvel[:, arm_dof]).max(1))
    if block_dof is not None:
      block_spin = np.maximum(
        block_spin, np.linalg.norm(qvel[:, block_dof + 3 : block_dof + 6], axis=1)
      )
  diverged = np.asarray(s.info["failed"]) > 0
  assert not diverged.any(), f"{int(diverged.sum())} of {B} episodes diverged"
  assert _finite(s.obs) and _finite(s.pipeline_state.qvel)
  np.testing.assert_array_less(link_speed, MAX_LINK_SPEED_FACTOR * env.max_joint_speed)
  np.testing.assert_array_less(block_spin, MAX_BLOCK_SPIN)


def test_max_joint_speed_is_validated_and_can_be_turned_off():
  with pytest.raises(ValueError, match="max_joint_speed"):
    envs.make("arm_reach", max_joint_speed=-1.0)
  assert envs.make("arm_reach", max_joint_speed=0.0).max_joint_speed == 0.0


def test_determinism(compiled):
  env = compiled.env

  def run(seed):
    s = compiled.reset(jax.random.split(jax.random.PRNGKey(seed), B))
    key = jax.random.PRNGKey(seed + 100)
    for _ in range(3):
      key, k = jax.random.split(key)
      s = compiled.step(s, jax.random.uniform(k, (B, env.action_size), minval=-1, maxval=1))
    return s

  a, b, c = run(3), run(3), run(4)
  np.testing.assert_array_equal(a.obs, b.obs)
  np.testing.assert_array_equal(a.pipeline_state.qpos, b.pipeline_state.qpos)
  assert not np.allclose(a.obs, c.obs)


def test_nonfinite_action_holds_and_fails(compiled):
  env = compiled.env
  s0 = compiled.state0
  good = jnp.zeros((B, env.action_size))
  bad = good.at[0, 2].set(jnp.nan).at[1, 6].set(jnp.inf).at[2, 0].set(-jnp.inf)
  s = compiled.step(s0, bad)
  # Rows 0-2 are held at their previous targets, failed and done; the others step normally.
  expected = np.array([1.0] * 3 + [0.0] * (B - 3))
  np.testing.assert_array_equal(s.info["failed"], expected)
  np.testing.assert_array_equal(s.done, expected)
  np.testing.assert_allclose(s.pipeline_state.ctrl[:3], s0.pipeline_state.ctrl[:3])
  assert not np.allclose(s.pipeline_state.ctrl[3], s0.pipeline_state.ctrl[3])
  assert _finite(s.obs) and _finite(s.pipeline_state.qpos) and _finite(s.reward)
  # Failure is latched: later finite actions keep failed/done at 1 and success at 0.
  s = compiled.step(s, good)
  np.testing.assert_array_equal(s.info["failed"][:3], 1.0)
  np.testing.assert_array_equal(s.done[:3], 1.0)
  np.testing.assert_array_equal(s.info["success"][:3], 0.0)


# ----------------------------------------------------------------------------- arm_reach


def test_reach_observation_layout(reach):
  s = reach.state0
  tcp = s.pipeline_state.site_xpos[:, reach.env._idx.tcp_site]  # pylint: disable=protected-access
  np.testing.assert_allclose(s.obs[:, 13:16], tcp, atol=1e-6)
  np.testing.assert_allclose(s.obs[:, 22:25], s.info["target"], atol=1e-6)
  np.testing.assert_allclose(s.obs[:, 25:28], s.info["target"] - tcp, atol=1e-6)
  np.testing.assert_allclose(
    s.metrics["tcp_to_target"], np.linalg.norm(s.info["target"] - tcp, axis=-1), rtol=1e-5
  )
  assert envs.detokenize(s.info["instruction"][0]) == "reach the target"


def test_reach_success_latches_with_one_reward(reach):
  env, s = reach.env, reach.state0
  idx = env._idx  # pylint: disable=protected-access
  # Move the target onto the tcp and hold the arm at its current target: distance ~0 < 2 cm.
  tcp = s.pipeline_state.site_xpos[:, idx.tcp_site]
  s = s.replace(info={**s.info, "target": tcp})
  hold = jax.vmap(lambda c: jnp.concatenate([common.normalise_q(idx, c[:6]), jnp.array([-1.0])]))(
    s.pipeline_state.ctrl
  )
  s1 = reach.step(s, hold)
  np.testing.assert_array_equal(s1.info["success"], 1.0)
  np.testing.assert_array_equal(s1.reward, 1.0)  # 1 on the step success first latches
  np.testing.assert_array_equal(s1.done, 1.0)  # terminate_on_success (default)
  np.testing.assert_array_equal(s1.metrics["success"], 1.0)
  # Drive the arm far away: success stays latched, reward is 0 from now on.
  away = hold.at[:, 1].set(-1.0)
  s2 = reach.step(reach.step(s1, away), away)
  assert float(jnp.min(s2.info["tcp_to_target"])) > 0.05
  np.testing.assert_array_equal(s2.info["success"], 1.0)
  np.testing.assert_array_equal(s2.reward, 0.0)


def test_reach_brax_training_wrap(reach):
  env = reach.env
  wrapped = brax_training.wrap(env, episode_length=env.horizon)
  s = jax.jit(wrapped.reset)(reach.keys)
  chex.assert_shape(s.obs, (B, env.observation_size))
  np.testing.assert_array_equal(s.info["first_obs"], s.obs)
  # The wrapped step traces through Vmap/Episode/AutoReset wrappers (shape-checked only:
  # compiling it again would cost as much as the env's own step).
  out = jax.eval_shape(wrapped.step, s, jnp.zeros((B, env.action_size)))
  chex.assert_shape([out.obs, out.done, out.info["steps"]], [(B, env.observation_size), (B,), (B,)])
  assert "success" in out.info["episode_metrics"]


def test_reach_options_noise_changes_obs_not_shapes():
  env = envs.make("arm_reach", obs_noise=0.01, action_noise=0.05)
  s = jax.jit(env.reset)(jax.random.PRNGKey(0))
  clean = jax.jit(_get("arm_reach").env.reset)(jax.random.PRNGKey(0))
  diff = np.asarray(s.obs - clean.obs)
  assert 0.001 < np.std(diff) < 0.02  # obs noise std 0.01 on every entry


# ----------------------------------------------------------------------------- arm_insert


def test_insert_observation_hides_target_and_lists_fixtures(compiled):
  if compiled.name != "arm_insert":
    pytest.skip("arm_insert only")
  env, s = compiled.env, compiled.state0
  # Fixture block of the observation: (x, y, cos yaw, sin yaw) for red, green, blue, the same
  # for every episode whatever the instruction (defaults: no fixture jitter).
  fixtures = np.asarray(s.obs[:, 34:46]).reshape(B, 3, 4)
  cfg = env.config
  expected = [
    [x, y, np.cos(yaw), np.sin(yaw)] for (x, y), yaw in zip(cfg.fixture_xy, cfg.fixture_yaw)
  ]
  np.testing.assert_allclose(fixtures, np.broadcast_to(expected, (B, 3, 4)), atol=1e-5)
  # The instruction names the target colour; different targets, same fixture observation.
  words = [envs.detokenize(i) for i in np.asarray(s.info["instruction"])]
  for w, t in zip(words, np.asarray(s.info["target_fixture"])):
    assert w == f"insert the block into the {['red', 'green', 'blue'][t]} fixture"
  assert len(set(words)) >= 2  # these seeds draw at least two different targets
  # block_to_target at reset: block centre (resting on the floor) to the seated pose.
  pb = s.pipeline_state.xpos[:, env._block_body]  # pylint: disable=protected-access
  seat = np.asarray(cfg.fixture_xy)[np.asarray(s.info["target_fixture"])]
  np.testing.assert_allclose(
    s.info["block_to_target"], np.linalg.norm(pb[:, :2] - seat, axis=-1), rtol=1e-4, atol=1e-5
  )


def test_insert_domain_randomisation_reset_and_trace():
  env = envs.make(
    "arm_insert",
    block_size_jitter=0.001,
    friction_jitter=0.2,
    fixture_pos_jitter=0.01,
    fixture_yaw_jitter=0.1,
  )
  keys = jax.random.split(jax.random.PRNGKey(2), 4)
  s = jax.jit(jax.vmap(env.reset))(keys)
  half = np.asarray(s.info["block_half_size"])
  assert np.all(np.abs(half - np.array([0.02, 0.02, 0.03])) <= 0.001 + 1e-7)
  assert np.unique(half[:, 0]).size == 4 and np.all(half[:, 0] == half[:, 1])
  assert np.all(np.abs(np.asarray(s.info["friction_scale"]) - 1.0) <= 0.2)
  fx = np.asarray(s.obs[:, 34:46]).reshape(4, 3, 4)[..., :2]
  assert 0 < np.max(np.abs(fx - np.asarray(env.config.fixture_xy))) <= 0.01 + 1e-6
  # The per-episode model (geom size, pair friction) traces through the batched step.
  out = jax.eval_shape(jax.vmap(env.step), s, jnp.zeros((4, env.action_size)))
  chex.assert_shape(out.obs, (4, env.observation_size))


def test_push_displaces_the_block_once():
  # push_step = 1: during step 1 (the second step) the block moves by push_offset on the
  # floor, whose length is push_distance; the other reset draws are those of the plain env.
  env = envs.make("arm_insert", push_step=1, push_distance=0.05)
  plain = envs.make("arm_insert")
  key = jax.random.PRNGKey(3)
  s = jax.jit(env.reset)(key)
  np.testing.assert_allclose(np.linalg.norm(s.info["push_offset"]), 0.05, rtol=1e-5)
  np.testing.assert_array_equal(s.obs, jax.jit(plain.reset)(key).obs)
  hold = env._q_to_action(s.pipeline_state.qpos[:6], -1.0)  # pylint: disable=protected-access
  step = jax.jit(env.step)
  block = []
  for _ in range(3):
    s = step(s, hold)
    block.append(np.asarray(s.obs[22:24]))  # block (x, y)
  np.testing.assert_allclose(block[1] - block[0], s.info["push_offset"], atol=2e-3)
  np.testing.assert_allclose(block[2], block[1], atol=2e-3)  # moved once, then at rest
  with pytest.raises(ValueError, match="push_step"):
    envs.make("arm_insert", push_step=-2)
