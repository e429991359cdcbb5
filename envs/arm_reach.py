"""arm_reach: the cfjax arm moves its tool centre point to a random target point.

Small and fast (no contacts at all), for tests and throughput baselines. Same arm, action
layout and interface as arm_insert; the instruction is the fixed "reach the target".

Observation [28]:
  [0:6]   joint angles, normalised to [-1, 1] over the joint ranges
  [6:12]  joint velocities x 0.1 (rad/s)
  [12]    gripper opening in [0, 1]
  [13:16] tcp position (m, world frame; base at the origin, floor z = 0)
  [16:22] tcp rotation, first two columns
  [22:25] target position
  [25:28] target - tcp
Action [7]: see envs.common (6 normalised joint targets + gripper command).
Success: ||tcp - target|| < success_radius (latched). Reward 1 on the step it latches
(+ optional dense shaping ``-dense_reward_scale * distance``).
"""

from __future__ import annotations

import dataclasses
import math

from envs import common

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from brax.envs.base import State

mjx = common.mjx

XML = "arm_reach.xml"
INSTRUCTION = "reach the target"


@dataclasses.dataclass(frozen=True)
class ArmReachConfig:
  """arm_reach options (validated on construction).

  Attributes:
    horizon: control steps per episode.
    control_hz: control rate; ``1 / (control_hz * timestep)`` physics substeps per step.
    timestep: physics timestep (s).
    max_joint_speed: rate limit (rad/s) of the arm's joint setpoints (the servo targets
      move toward the commanded joint targets no faster than this; 0 = off). pi rad/s is
      a typical industrial arm's joint speed and above every speed the scripted expert asks.
    solver_iterations, ls_iterations, cone: MuJoCo's constraint solver (``opt.iterations``,
      ``opt.ls_iterations``, ``opt.cone``: "pyramidal" or "elliptic"); the defaults are the
      measured choice (docs/envs.md, "MJX configuration").
    physics: what steps the physics: "mjx" (MJX, inside the jitted program), "mujoco" (C
      MuJoCo through one host callback per control step, envs/host_physics.py), or "auto"
      ("mujoco" on a CPU backend, "mjx" on GPU/TPU).
    home_tcp: tcp position of the home pose (pointing down, facing +x).
    init_qpos_noise: uniform +- noise (rad) on the home joint angles at reset.
    target_low, target_high: box the target is drawn from (m).
    success_radius: tcp-target distance that counts as reached (m).
    obs_noise: std of Gaussian noise added to every observation entry.
    action_noise: std of Gaussian noise added to the (normalised) action before clipping.
    dense_reward: add ``-dense_reward_scale * distance`` each step.
    dense_reward_scale: scale of the dense term.
    terminate_on_success: done = 1 once success latches.
    expert_noise: std (m) of the expert's per-step tcp waypoint noise while moving.
    expert_path_scale: scale of the expert's random path bulge (0 = straight lines).
  """

  horizon: int = 50
  control_hz: float = 10.0
  timestep: float = 0.01
  max_joint_speed: float = math.pi
  solver_iterations: int = 4
  ls_iterations: int = 8
  cone: str = "pyramidal"
  physics: str = "auto"
  home_tcp: tuple = (0.30, 0.0, 0.25)
  init_qpos_noise: float = 0.02
  target_low: tuple = (0.25, -0.25, 0.08)
  target_high: tuple = (0.55, 0.25, 0.35)
  success_radius: float = 0.02
  obs_noise: float = 0.0
  action_noise: float = 0.0
  dense_reward: bool = False
  dense_reward_scale: float = 0.1
  terminate_on_success: bool = True
  expert_noise: float = 0.001
  expert_path_scale: float = 1.0

  def __post_init__(self):
    common.check_int("horizon", self.horizon, 1)
    common.check_arm_config(self)
    common.check_vec("target_low", self.target_low, 3)
    common.check_vec("target_high", self.target_high, 3)
    if any(lo > hi for lo, hi in zip(self.target_low, self.target_high)):
      raise ValueError(f"target_low={self.target_low} must be <= target_high={self.target_high}")
    for name in (
      "init_qpos_noise",
      "obs_noise",
      "action_noise",
      "dense_reward_scale",
      "expert_noise",
      "expert_path_scale",
    ):
      common.check_positive(name, getattr(self, name), allow_zero=True)
    common.check_positive("success_radius", self.success_radius)
    for name in ("dense_reward", "terminate_on_success"):
      if not isinstance(getattr(self, name), bool):
        raise ValueError(f"{name} must be a bool, got {getattr(self, name)!r}")


def default_config() -> ArmReachConfig:
  return ArmReachConfig()


class ArmReach(common.ArmEnv):
  """The arm_reach task (Brax ``Env``; unbatched, pure)."""

  name = "arm_reach"

  def __init__(self, config: ArmReachConfig | None = None, **overrides):
    config = common.replace_config(config or default_config(), overrides)
    self.config = config
    mj_model = mujoco.MjModel.from_xml_path(f"{common.ASSET_DIR}/{XML}")
    common.set_solver(mj_model, config)
    self._init_model(mj_model, config, config.horizon)
    idx = self._idx
    heading = math.atan2(config.home_tcp[1], config.home_tcp[0])
    self._home_q = common.ik_numpy(
      mj_model,
      idx,
      np.asarray(config.home_tcp),
      np.asarray(common.top_down(heading)),
      np.array([heading, 0.3, 1.2, 0.0, 1.5, 0.0]),
    )
    self._target_mocap = int(
      mj_model.body_mocapid[mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, "target")]
    )
    self._instruction = common.tokenize(INSTRUCTION)

  @property
  def observation_size(self) -> int:
    return 28

  def _obs(self, d, target, key):
    tcp = d.site_xpos[self._idx.tcp_site]
    obs = jnp.concatenate([self._arm_obs(d), target, target - tcp])
    if self.config.obs_noise > 0:
      obs = obs + self.config.obs_noise * jax.random.normal(key, obs.shape)
    return obs

  def reset(self, rng: jax.Array) -> State:
    """rng [2] -> State. Draws the target, the initial arm pose and the expert's plan."""
    chex.assert_shape(rng, (2,))
    cfg, idx = self.config, self._idx
    k_q, k_target, k_exp, k_obs, k_next = jax.random.split(rng, 5)
    q0 = jnp.asarray(self._home_q) + jax.random.uniform(
      k_q, (common.NUM_ARM_JOINTS,), minval=-cfg.init_qpos_noise, maxval=cfg.init_qpos_noise
    )
    target = jax.random.uniform(
      k_target, (3,), minval=jnp.asarray(cfg.target_low), maxval=jnp.asarray(cfg.target_high)
    )
    d = mjx.make_data(self._mjx_model)
    qpos = d.qpos.at[idx.arm_qpos].set(q0).at[idx.finger_qpos].set(common.FINGER_OPEN)
    ctrl = common.action_to_ctrl(idx, self._mj_model.nu, self._q_to_action(q0, -1.0))
    d = d.replace(qpos=qpos, ctrl=ctrl, mocap_pos=d.mocap_pos.at[self._target_mocap].set(target))
    d = mjx.kinematics(self._mjx_model, d)  # positions for the observation; step does the rest
    tcp = d.site_xpos[idx.tcp_site]
    dist = jnp.linalg.norm(tcp - target)
    k_dur, k_start, k_bulge = jax.random.split(k_exp, 3)
    expert = {
      "tcp0": tcp,
      "t_start": jax.random.uniform(k_start, (), minval=0.0, maxval=3.0),
      "t_move": jax.random.uniform(k_dur, (), minval=12.0, maxval=22.0),
      "bulge": cfg.expert_path_scale * 0.05 * jax.random.normal(k_bulge, (3,)),
    }
    info = {
      "instruction": jnp.asarray(self._instruction),
      "success": jnp.zeros(()),
      "failed": jnp.zeros(()),
      "step": jnp.zeros((), jnp.int32),
      "target": target,
      "tcp_to_target": dist,
      "expert": expert,
      "rng": k_next,
    }
    metrics = {"success": jnp.zeros(()), "tcp_to_target": dist}
    return State(
      pipeline_state=d,
      obs=self._obs(d, target, k_obs),
      reward=jnp.zeros(()),
      done=jnp.zeros(()),
      metrics=metrics,
      info=info,
    )

  def step(self, state: State, action: jax.Array) -> State:
    """State, action [7] -> State after one control step (``n_substeps`` physics steps)."""
    chex.assert_shape(action, (common.ACTION_SIZE,))
    cfg, idx = self.config, self._idx
    info = dict(state.info)
    k_next, k_act, k_obs = jax.random.split(info["rng"], 3)
    d, _, ok = self._guarded_step(state.pipeline_state, action, k_act, cfg.action_noise)
    failed = jnp.maximum(info["failed"], 1.0 - ok.astype(jnp.float32))
    target = info["target"]
    dist = jnp.linalg.norm(d.site_xpos[idx.tcp_site] - target)
    reached = (dist < cfg.success_radius) & (failed == 0)
    success = jnp.maximum(info["success"], reached.astype(jnp.float32))
    reward = success - info["success"]
    if cfg.dense_reward:
      reward = reward - cfg.dense_reward_scale * dist
    step = info["step"] + 1
    done = common.step_done(step, cfg.horizon, success, failed, cfg.terminate_on_success)
    info.update(success=success, failed=failed, step=step, tcp_to_target=dist, rng=k_next)
    metrics = {"success": success, "tcp_to_target": dist}
    return state.replace(
      pipeline_state=d,
      obs=self._obs(d, target, k_obs),
      reward=reward,
      done=done,
      metrics=metrics,
      info=info,
    )

  def expert(self, state: State, key: jax.Array) -> jax.Array:
    """Scripted expert: min-jerk tcp path home -> target with a random bulge, solved by IK.

    Returns:
      action [7] (gripper open).
    """
    chex.assert_shape(key, (2,))
    cfg, idx = self.config, self._idx
    d, info = state.pipeline_state, state.info
    ex = info["expert"]
    t = info["step"].astype(jnp.float32) + 1.0  # the action acts until the next step
    s = common.min_jerk((t - ex["t_start"]) / ex["t_move"])
    p0, p1 = ex["tcp0"], info["target"]
    pos = p0 + (p1 - p0) * s + ex["bulge"] * jnp.sin(math.pi * s)
    moving = (s > 0) & (s < 1)
    pos = pos + moving * cfg.expert_noise * jax.random.normal(key, (3,))
    mat = common.top_down(jnp.arctan2(pos[1], pos[0]))
    q = self._ik(d.ctrl[idx.arm_ctrl], pos, mat)
    return self._q_to_action(q, -1.0)
