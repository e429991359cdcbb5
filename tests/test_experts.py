"""Tests of the scripted experts and their helpers (min-jerk, rotations, IK on MJX).

The batched env step compiled here is the same computation as in test_envs.py (same batch
size), so within one pytest session the persistent compilation cache serves it.
"""

import math

import cfjax  # noqa: F401  (XLA flags before jax)

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mujoco

import envs
from envs import common

B = 8


class HelpersTest(chex.TestCase):
  @chex.variants(with_jit=True, without_jit=True)
  def test_min_jerk_hand_values(self):
    fn = self.variant(common.min_jerk)
    # 10 s^3 - 15 s^4 + 6 s^5: s = 0.25 -> 0.15625 - 0.05859375 + 0.005859375 = 0.103515625;
    # s = 0.5 -> 1.25 - 0.9375 + 0.1875 = 0.5; clipped outside [0, 1].
    np.testing.assert_allclose(
      fn(jnp.array([-1.0, 0.0, 0.25, 0.5, 1.0, 2.0])),
      [0.0, 0.0, 0.103515625, 0.5, 1.0, 1.0],
      atol=1e-7,
    )

  @chex.variants(with_jit=True, without_jit=True)
  def test_quaternion_roundtrip_and_slerp(self):
    rot = common.rot_z(jnp.float32(math.pi / 2))
    q = self.variant(common.mat_to_quat)(rot)
    # 90 deg about z: (cos 45, 0, 0, sin 45).
    np.testing.assert_allclose(q, [math.sqrt(0.5), 0, 0, math.sqrt(0.5)], atol=1e-6)
    np.testing.assert_allclose(common.quat_to_mat(q), rot, atol=1e-6)
    # Half way from identity to 90 deg about z is 45 deg about z: (cos 22.5, 0, 0, sin 22.5).
    mid = self.variant(common.slerp)(jnp.array([1.0, 0, 0, 0]), q, 0.5)
    np.testing.assert_allclose(mid, [math.cos(math.pi / 8), 0, 0, math.sin(math.pi / 8)], atol=1e-6)
    # A 180 deg rotation (trace = -1) takes the other branch of mat_to_quat.
    flip = common.top_down(jnp.float32(0.0))  # diag(-1, 1, -1) = 180 deg about y
    np.testing.assert_allclose(
      jnp.abs(self.variant(common.mat_to_quat)(flip)), [0, 0, 1, 0], atol=1e-6
    )

  def test_top_down_frame(self):
    r = np.asarray(common.top_down(jnp.float32(0.3)))
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-6)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(r[:, 2], [0, 0, -1], atol=1e-7)  # approach straight down
    # The closing direction y = (-sin, cos, 0) is perpendicular to the heading.
    np.testing.assert_allclose(r[:, 1], [-math.sin(0.3), math.cos(0.3), 0], atol=1e-6)

  def test_wrap_angle(self):
    # 100 deg modulo 90 deg -> 10 deg; -50 deg -> 40 deg.
    np.testing.assert_allclose(
      common.wrap_angle(jnp.radians(jnp.array([100.0, -50.0])), math.pi / 2),
      np.radians([10.0, 40.0]),
      atol=1e-6,
    )


@pytest.fixture(scope="module")
def reach():
  return envs.make("arm_reach")


def test_ik_on_mjx_kinematics_converges(reach):
  ik, tcp_pose, _ = common.make_ik(reach._ik_model, reach._ik_index, iterations=10)  # pylint: disable=protected-access
  q_home = jnp.asarray(reach._home_q, jnp.float32)  # pylint: disable=protected-access
  # Targets 3-8 cm from the home tcp (0.30, 0, 0.25), pointing down, headings up to 0.3 rad.
  targets = jnp.array(
    [[0.33, 0.0, 0.25], [0.30, 0.05, 0.22], [0.36, -0.04, 0.28], [0.27, 0.02, 0.20]]
  )
  yaws = jnp.array([0.0, 0.2, -0.3, 0.1])

  def solve(p, y):
    q = ik(q_home, p, common.top_down(y))
    return q, tcp_pose(q)

  qs, (pos, mat) = jax.jit(jax.vmap(solve))(targets, yaws)
  np.testing.assert_allclose(pos, targets, atol=1e-5)
  np.testing.assert_allclose(mat, jax.vmap(common.top_down)(yaws), atol=1e-4)
  # The arm-only IK model agrees with the task model (C MuJoCo on the env's own model).
  m = reach.mj_model
  d = mujoco.MjData(m)
  for q, target in zip(np.asarray(qs), np.asarray(targets)):
    d.qpos[:6] = q
    mujoco.mj_kinematics(m, d)
    np.testing.assert_allclose(d.site_xpos[reach._idx.tcp_site], target, atol=1e-5)  # pylint: disable=protected-access


def test_geometric_jacobian_matches_mj_jac_site(reach):
  _, _, tcp_jacobian = common.make_ik(reach._ik_model, reach._ik_index)  # pylint: disable=protected-access
  q = np.array([0.4, 0.3, 1.7, -0.5, 0.9, 0.2])
  _, _, jac = jax.jit(tcp_jacobian)(jnp.asarray(q, jnp.float32))
  m = reach.mj_model
  d = mujoco.MjData(m)
  d.qpos[:6] = q
  mujoco.mj_forward(m, d)
  jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
  mujoco.mj_jacSite(m, d, jacp, jacr, reach._idx.tcp_site)  # pylint: disable=protected-access
  np.testing.assert_allclose(jac, np.concatenate([jacp, jacr])[:, :6], atol=1e-5)


def _expert_rollout(name):
  env = envs.make(name)
  reset = jax.jit(jax.vmap(env.reset))
  step = jax.jit(jax.vmap(env.step))
  expert = jax.jit(jax.vmap(env.expert))
  s = reset(jax.random.split(jax.random.PRNGKey(0), B))
  key = jax.random.PRNGKey(1)
  actions = []
  for _ in range(env.horizon):
    key, k = jax.random.split(key)
    a = expert(s, jax.random.split(k, B))
    actions.append(a)
    s = step(s, a)
  return env, s, jnp.stack(actions, 1), expert


@pytest.fixture(scope="module")
def reach_rollout():
  return _expert_rollout("arm_reach")


@pytest.fixture(scope="module")
def insert_rollout():
  return _expert_rollout("arm_insert")


def test_reach_expert_succeeds(reach_rollout):
  env, s, actions, _ = reach_rollout
  chex.assert_shape(actions, (B, env.horizon, env.action_size))
  np.testing.assert_array_equal(s.info["success"], 1.0)
  assert float(jnp.max(jnp.abs(actions))) <= 1.0
  # Human-like: the commanded joints move smoothly (max per-step change of a normalised
  # target well below the full range).
  assert float(jnp.max(jnp.abs(jnp.diff(actions[..., :6], axis=1)))) < 0.15


def test_insert_expert_succeeds(insert_rollout):
  env, s, actions, _ = insert_rollout
  chex.assert_shape(actions, (B, env.horizon, env.action_size))
  assert float(jnp.mean(s.info["success"])) >= 7 / 8, s.info["success"]
  np.testing.assert_array_equal(s.info["failed"], 0.0)
  # All three fixtures are exercised by these seeds' instructions, so reading it matters.
  assert len(set(np.asarray(s.info["target_fixture"]).tolist())) >= 2
  # The gripper opens (-1) at the start and is closed (+1) while carrying.
  np.testing.assert_array_equal(actions[:, 0, 6], -1.0)
  assert float(jnp.mean(actions[:, 35, 6])) == pytest.approx(1.0)


def test_insert_expert_noise_and_plans_differ(insert_rollout):
  env, _, _, expert = insert_rollout
  s = jax.jit(jax.vmap(env.reset))(jnp.stack([jax.random.PRNGKey(5)] * B))
  # Same state, different keys: the per-step noise injection changes the action in the
  # free-motion "approach" phase (std 1 mm at the tcp).
  a1 = expert(s, jax.random.split(jax.random.PRNGKey(0), B))
  a2 = expert(s, jax.random.split(jax.random.PRNGKey(1), B))
  assert 0 < float(jnp.max(jnp.abs(a1 - a2))) < 0.02
  # Same key: deterministic.
  np.testing.assert_array_equal(a1, expert(s, jax.random.split(jax.random.PRNGKey(0), B)))
  # Different episodes draw different plans (phase timings).
  s2 = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(6), B))
  ends = np.asarray(s2.info["expert"]["phase_end"])
  assert np.unique(ends[:, -1]).size == B
