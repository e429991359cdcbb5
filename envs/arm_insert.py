"""arm_insert: pick a block from a random pose and insert it into the instructed fixture.

The cfjax arm (6 DoF + parallel gripper) faces a square block (default 4 x 4 x 6 cm) lying at
a random position and yaw in a workspace region, and three fixtures (red, green, blue square
pockets, 2 mm clearance per side at the default) at distinct places. The instruction
("insert the block into the <colour> fixture", token ids in ``info["instruction"]``) picks
the target; the observation contains every fixture's pose but not which one is the target.

Observation [46]:
  [0:22]  arm (envs.common.ArmEnv._arm_obs): normalised q [6], 0.1 * qdot [6], gripper
          opening [1], tcp position [3], tcp rotation first two columns [6]
  [22:25] block position   [25:31] block rotation, first two columns
  [31:34] block - tcp
  [34:46] fixtures red, green, blue: (x, y, cos yaw, sin yaw) each
Action [7]: 6 joint-position targets normalised to [-1, 1] over the joint ranges + gripper
  command (-1 open, +1 closed); clipped.
Success (latched): the block is upright (tilt < 10 deg), its centre within
  ``2 * fixture_clearance`` of the target pocket's axis, and its bottom at most
  ``wall_height - insert_depth`` above the floor (seated ``insert_depth`` deep).
Reward: 1 on the step success first latches; optional dense shaping
  ``-dense_reward_scale * block_to_target``. ``info/metrics["block_to_target"]``: distance from
  the block centre to its fully seated pose in the target fixture (m).
Non-finite action: replaced by the previous controls (hold), episode marked failed and done;
  a non-finite physics result keeps the pre-step state (same marking). See docs/envs.md.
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

XML = "arm_insert.xml"
COLOURS = ("red", "green", "blue")
NUM_FIXTURES = len(COLOURS)
PAD_HALF_HEIGHT = 0.015  # finger pad half-extent along the tool axis (arm.xml)

# Expert phases and their nominal durations in control steps (randomised +-20% per episode).
PHASES = ("approach", "descend", "grasp", "lift", "carry", "align", "insert", "release")
PHASE_STEPS = (12.0, 6.0, 4.0, 5.0, 14.0, 4.0, 8.0, 4.0)


@dataclasses.dataclass(frozen=True)
class ArmInsertConfig:
  """arm_insert options (validated on construction). Lengths in metres, angles in radians.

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
    init_qpos_noise: uniform +- noise on the home joint angles at reset.
    block_half_size: block half extents (x, y, z).
    block_region_low, block_region_high: (x, y) box the block centre is drawn from.
    block_yaw_range: block yaw drawn uniformly from [-range, range] (pi/4 covers every
      pose of a square block).
    fixture_xy: (x, y) of the red, green and blue fixtures.
    fixture_yaw: yaw of each fixture.
    fixture_clearance: gap between block face and pocket wall, per side.
    wall_height: pocket depth (height of the fixture walls).
    wall_thickness: fixture wall thickness.
    insert_depth: how deep the block must sit in the pocket for success.
    fixture_pos_jitter: domain randomisation: uniform +- offset of each fixture's (x, y).
    fixture_yaw_jitter: domain randomisation: uniform +- offset of each fixture's yaw.
    block_size_jitter: domain randomisation: uniform +- change of each block half extent
      (<= fixture_clearance / 2 so that the block always fits).
    friction_jitter: domain randomisation: relative +- change of the block's contact
      friction (pads, floor, walls), e.g. 0.2 = x U[0.8, 1.2].
    obs_noise: std of Gaussian noise added to every observation entry.
    action_noise: std of Gaussian noise added to the normalised action before clipping.
    dense_reward: add ``-dense_reward_scale * block_to_target`` each step.
    dense_reward_scale: scale of the dense term.
    terminate_on_success: done = 1 once success latches.
    expert_noise: std of the expert's per-step tcp waypoint noise in free motion.
    expert_path_scale: scale of the expert's random path bulges (0 = straight lines).
    push_step: perturbation test: at this control step the block is displaced on the floor
      by ``push_distance`` in a direction drawn at reset (-1 = never). Pushed at a step
      before the grasp (the expert grasps from step ~16 on), a policy must re-aim from the
      observation; how fast it does measures its reaction (experiments/perturbation.py).
      The scripted expert plans from the reset pose and does not re-aim.
    push_distance: the displacement (m) of ``push_step``.
  """

  horizon: int = 80
  control_hz: float = 10.0
  timestep: float = 0.005
  max_joint_speed: float = math.pi
  solver_iterations: int = 6
  ls_iterations: int = 8
  cone: str = "pyramidal"
  physics: str = "auto"
  home_tcp: tuple = (0.30, 0.0, 0.25)
  init_qpos_noise: float = 0.02
  block_half_size: tuple = (0.02, 0.02, 0.03)
  block_region_low: tuple = (0.28, -0.10)
  block_region_high: tuple = (0.42, 0.10)
  block_yaw_range: float = math.pi / 4
  fixture_xy: tuple = ((0.35, 0.30), (0.35, -0.30), (0.56, 0.0))
  fixture_yaw: tuple = (0.35, -0.35, 0.0)
  fixture_clearance: float = 0.002
  wall_height: float = 0.025
  wall_thickness: float = 0.008
  insert_depth: float = 0.02
  fixture_pos_jitter: float = 0.0
  fixture_yaw_jitter: float = 0.0
  block_size_jitter: float = 0.0
  friction_jitter: float = 0.0
  obs_noise: float = 0.0
  action_noise: float = 0.0
  dense_reward: bool = False
  dense_reward_scale: float = 0.1
  terminate_on_success: bool = True
  expert_noise: float = 0.001
  expert_path_scale: float = 1.0
  push_step: int = -1
  push_distance: float = 0.03

  def __post_init__(self):
    common.check_int("horizon", self.horizon, 1)
    common.check_int("push_step", self.push_step, -1)
    common.check_positive("push_distance", self.push_distance, allow_zero=True)
    common.check_arm_config(self)
    common.check_vec("block_half_size", self.block_half_size, 3)
    if min(self.block_half_size) <= 0.005:
      raise ValueError(f"block_half_size must be > 0.005 m each, got {self.block_half_size}")
    if abs(self.block_half_size[0] - self.block_half_size[1]) > 1e-9:
      raise ValueError(
        f"block_half_size must be square in x, y (the pocket is), got {self.block_half_size}"
      )
    common.check_vec("block_region_low", self.block_region_low, 2)
    common.check_vec("block_region_high", self.block_region_high, 2)
    if any(lo > hi for lo, hi in zip(self.block_region_low, self.block_region_high)):
      raise ValueError(
        f"block_region_low={self.block_region_low} must be <= "
        f"block_region_high={self.block_region_high}"
      )
    if len(self.fixture_xy) != NUM_FIXTURES or len(self.fixture_yaw) != NUM_FIXTURES:
      raise ValueError(
        f"fixture_xy and fixture_yaw need {NUM_FIXTURES} entries ({COLOURS}), "
        f"got {self.fixture_xy!r}, {self.fixture_yaw!r}"
      )
    for xy in self.fixture_xy:
      common.check_vec("fixture_xy entry", xy, 2)
    common.check_vec("fixture_yaw", self.fixture_yaw, NUM_FIXTURES)
    for name in ("fixture_clearance", "wall_height", "wall_thickness", "insert_depth"):
      common.check_positive(name, getattr(self, name))
    if self.insert_depth > self.wall_height:
      raise ValueError(
        f"insert_depth={self.insert_depth} must be <= wall_height={self.wall_height}"
      )
    if self.wall_height >= 2 * self.block_half_size[2] - 2 * PAD_HALF_HEIGHT:
      raise ValueError(
        f"wall_height={self.wall_height} leaves no room for the finger pads above the "
        f"walls; it must be < {2 * self.block_half_size[2] - 2 * PAD_HALF_HEIGHT:.3f} for "
        f"block_half_size={self.block_half_size}"
      )
    for name in (
      "init_qpos_noise",
      "block_yaw_range",
      "fixture_pos_jitter",
      "fixture_yaw_jitter",
      "block_size_jitter",
      "friction_jitter",
      "obs_noise",
      "action_noise",
      "dense_reward_scale",
      "expert_noise",
      "expert_path_scale",
    ):
      common.check_positive(name, getattr(self, name), allow_zero=True)
    if self.block_size_jitter > 0.5 * self.fixture_clearance:
      raise ValueError(
        f"block_size_jitter={self.block_size_jitter} must be <= "
        f"fixture_clearance / 2 = {0.5 * self.fixture_clearance}"
      )
    if self.friction_jitter >= 1:
      raise ValueError(f"friction_jitter must be < 1, got {self.friction_jitter}")
    for name in ("dense_reward", "terminate_on_success"):
      if not isinstance(getattr(self, name), bool):
        raise ValueError(f"{name} must be a bool, got {getattr(self, name)!r}")


def default_config() -> ArmInsertConfig:
  return ArmInsertConfig()


def _build_model(cfg: ArmInsertConfig) -> mujoco.MjModel:
  """Compiles arm_insert.xml with the block and fixture geometry of ``cfg``."""
  spec = mujoco.MjSpec.from_file(f"{common.ASSET_DIR}/{XML}")
  spec.geom("block").size = list(cfg.block_half_size)
  inner = cfg.block_half_size[0] + cfg.fixture_clearance
  half_t, half_h = 0.5 * cfg.wall_thickness, 0.5 * cfg.wall_height
  along = inner + cfg.wall_thickness  # half length: the walls overlap at the corners
  off = inner + half_t
  walls = [
    ((off, 0), (half_t, along)),
    ((-off, 0), (half_t, along)),
    ((0, off), (along, half_t)),
    ((0, -off), (along, half_t)),
  ]
  for colour in COLOURS:
    for j, ((px, py), (sx, sy)) in enumerate(walls):
      g = spec.geom(f"{colour}_wall{j}")
      g.pos = [px, py, half_h]
      g.size = [sx, sy, half_h]
    spec.geom(f"{colour}_base").size = [along + half_t, along + half_t, 0.0005]
  return spec.compile()


class ArmInsert(common.ArmEnv):
  """The arm_insert task (Brax ``Env``; unbatched, pure)."""

  name = "arm_insert"

  def __init__(self, config: ArmInsertConfig | None = None, **overrides):
    config = common.replace_config(config or default_config(), overrides)
    self.config = config
    mj_model = _build_model(config)
    common.set_solver(mj_model, config)
    self._init_model(mj_model, config, config.horizon)
    heading = math.atan2(config.home_tcp[1], config.home_tcp[0])
    self._home_q = common.ik_numpy(
      mj_model,
      self._idx,
      np.asarray(config.home_tcp),
      np.asarray(common.top_down(heading)),
      np.array([heading, 0.3, 1.2, 0.0, 1.5, 0.0]),
    )
    name2id = lambda t, n: mujoco.mj_name2id(mj_model, t, n)
    self._block_body = name2id(mujoco.mjtObj.mjOBJ_BODY, "block")
    self._block_geom = name2id(mujoco.mjtObj.mjOBJ_GEOM, "block")
    jnt = name2id(mujoco.mjtObj.mjOBJ_JOINT, "block")
    self._block_qpos = int(mj_model.jnt_qposadr[jnt])
    self._block_dof = int(mj_model.jnt_dofadr[jnt])
    self._fixture_mocap = np.array(
      [mj_model.body_mocapid[name2id(mujoco.mjtObj.mjOBJ_BODY, f"{c}_fixture")] for c in COLOURS]
    )
    # Every contact pair touches the block; friction DR scales all of them.
    self._block_pairs = np.array(
      [
        i
        for i in range(mj_model.npair)
        if self._block_geom in (mj_model.pair_geom1[i], mj_model.pair_geom2[i])
      ]
    )
    self._instructions = np.stack(
      [common.tokenize(f"insert the block into the {c} fixture") for c in COLOURS]
    )
    self._pad_half = float(mj_model.geom_size[name2id(mujoco.mjtObj.mjOBJ_GEOM, "pad_left"), 2])

  @property
  def observation_size(self) -> int:
    return 46

  # --------------------------------------------------------------------------- helpers

  def _model_fields(self, info) -> dict:
    """The model fields this episode's domain randomisation changes (none when off)."""
    cfg, mx = self.config, self._mjx_model
    fields = {}
    if cfg.block_size_jitter > 0:
      size = info["block_half_size"]
      fields["geom_size"] = mx.geom_size.at[self._block_geom].set(size)
      fields["geom_rbound"] = mx.geom_rbound.at[self._block_geom].set(jnp.linalg.norm(size))
    if cfg.friction_jitter > 0:
      pairs = jnp.asarray(self._block_pairs)
      fields["pair_friction"] = mx.pair_friction.at[pairs].multiply(info["friction_scale"])
    return fields

  def _fixture_poses(self, d):
    """[3, 4]: (x, y, cos yaw, sin yaw) of the red, green, blue fixtures."""
    pos = d.mocap_pos[self._fixture_mocap]
    quat = d.mocap_quat[self._fixture_mocap]
    yaw = 2.0 * jnp.arctan2(quat[:, 3], quat[:, 0])  # rotations about z only
    return jnp.concatenate([pos[:, :2], jnp.cos(yaw)[:, None], jnp.sin(yaw)[:, None]], -1)

  def _obs(self, d, key):
    idx = self._idx
    tcp = d.site_xpos[idx.tcp_site]
    pb, rb = d.xpos[self._block_body], d.xmat[self._block_body]
    obs = jnp.concatenate(
      [self._arm_obs(d), pb, rb[:, 0], rb[:, 1], pb - tcp, self._fixture_poses(d).reshape(-1)]
    )
    if self.config.obs_noise > 0:
      obs = obs + self.config.obs_noise * jax.random.normal(key, obs.shape)
    return obs

  def _task(self, d, info):
    """(seated: bool[], block_to_target: float[]) for the episode's target fixture."""
    cfg = self.config
    hz = info["block_half_size"][2]
    pb, rb = d.xpos[self._block_body], d.xmat[self._block_body]
    fixture = d.mocap_pos[self._fixture_mocap][info["target_fixture"]]
    seated_pos = jnp.array([fixture[0], fixture[1], hz])
    upright = rb[2, 2] > math.cos(math.radians(10.0))
    centred = jnp.linalg.norm(pb[:2] - fixture[:2]) < 2.0 * cfg.fixture_clearance
    deep = pb[2] - hz <= cfg.wall_height - cfg.insert_depth
    return upright & centred & deep, jnp.linalg.norm(pb - seated_pos)

  # --------------------------------------------------------------------------- interface

  def reset(self, rng: jax.Array) -> State:
    """rng [2] -> State: random arm pose, block pose, target fixture, DR and expert plan."""
    chex.assert_shape(rng, (2,))
    cfg, idx = self.config, self._idx
    (k_q, k_xy, k_yaw, k_target, k_fpos, k_fyaw, k_size, k_fric, k_exp, k_obs, k_next) = (
      jax.random.split(rng, 11)
    )
    u = lambda k, shape, r: jax.random.uniform(k, shape, minval=-r, maxval=r)
    q0 = jnp.asarray(self._home_q) + u(k_q, (common.NUM_ARM_JOINTS,), cfg.init_qpos_noise)
    half = jnp.asarray(cfg.block_half_size) + u(k_size, (3,), cfg.block_size_jitter)
    half = half.at[1].set(half[0])  # keep the block square
    block_xy = jax.random.uniform(
      k_xy,
      (2,),
      minval=jnp.asarray(cfg.block_region_low),
      maxval=jnp.asarray(cfg.block_region_high),
    )
    block_yaw = u(k_yaw, (), cfg.block_yaw_range)
    target = jax.random.randint(k_target, (), 0, NUM_FIXTURES)
    f_xy = jnp.asarray(cfg.fixture_xy) + u(k_fpos, (NUM_FIXTURES, 2), cfg.fixture_pos_jitter)
    f_yaw = jnp.asarray(cfg.fixture_yaw) + u(k_fyaw, (NUM_FIXTURES,), cfg.fixture_yaw_jitter)
    f_pos = jnp.concatenate([f_xy, jnp.zeros((NUM_FIXTURES, 1))], -1)
    f_quat = jnp.stack(
      [jnp.cos(f_yaw / 2), jnp.zeros_like(f_yaw), jnp.zeros_like(f_yaw), jnp.sin(f_yaw / 2)], -1
    )

    d = mjx.make_data(self._mjx_model)
    block_quat = jnp.array([jnp.cos(block_yaw / 2), 0.0, 0.0, jnp.sin(block_yaw / 2)])
    block_qpos = jnp.concatenate([block_xy, half[2:3], block_quat])
    qpos = (
      d.qpos.at[idx.arm_qpos]
      .set(q0)
      .at[idx.finger_qpos]
      .set(common.FINGER_OPEN)
      .at[self._block_qpos : self._block_qpos + 7]
      .set(block_qpos)
    )
    ctrl = common.action_to_ctrl(idx, self._mj_model.nu, self._q_to_action(q0, -1.0))
    d = d.replace(
      qpos=qpos,
      ctrl=ctrl,
      mocap_pos=d.mocap_pos.at[self._fixture_mocap].set(f_pos),
      mocap_quat=d.mocap_quat.at[self._fixture_mocap].set(f_quat),
    )
    d = mjx.kinematics(self._mjx_model, d)  # positions for the observation; step does the rest

    info = {
      "instruction": jnp.asarray(self._instructions)[target],
      "target_fixture": target,
      "success": jnp.zeros(()),
      "failed": jnp.zeros(()),
      "step": jnp.zeros((), jnp.int32),
      "block_half_size": half,
      "friction_scale": 1.0 + u(k_fric, (), cfg.friction_jitter),
      "rng": k_next,
    }
    _, dist = self._task(d, info)
    info["block_to_target"] = dist
    info["expert"] = self._expert_plan(k_exp, d, block_xy, block_yaw, half)
    if cfg.push_step >= 0:
      # Only with a push (so the default env's compiled reset is unchanged), from a key of
      # its own (fold_in), so the other reset draws stay as they were.
      push_angle = jax.random.uniform(jax.random.fold_in(rng, 0x9054), (), maxval=2 * math.pi)
      info["push_offset"] = cfg.push_distance * jnp.stack(
        [jnp.cos(push_angle), jnp.sin(push_angle)]
      )
    metrics = {"success": jnp.zeros(()), "block_to_target": dist}
    return State(
      pipeline_state=d,
      obs=self._obs(d, k_obs),
      reward=jnp.zeros(()),
      done=jnp.zeros(()),
      metrics=metrics,
      info=info,
    )

  def step(self, state: State, action: jax.Array) -> State:
    """State, action [7] -> State after one control step (``n_substeps`` physics steps)."""
    chex.assert_shape(action, (common.ACTION_SIZE,))
    cfg = self.config
    info = dict(state.info)
    k_next, k_act, k_obs = jax.random.split(info["rng"], 3)
    d = state.pipeline_state
    if cfg.push_step >= 0:
      d = self._push(d, info)
    d, _, ok = self._guarded_step(d, action, k_act, cfg.action_noise, self._model_fields(info))
    failed = jnp.maximum(info["failed"], 1.0 - ok.astype(jnp.float32))
    seated, dist = self._task(d, info)
    success = jnp.maximum(info["success"], (seated & (failed == 0)).astype(jnp.float32))
    reward = success - info["success"]
    if cfg.dense_reward:
      reward = reward - cfg.dense_reward_scale * dist
    step = info["step"] + 1
    done = common.step_done(step, cfg.horizon, success, failed, cfg.terminate_on_success)
    info.update(success=success, failed=failed, step=step, block_to_target=dist, rng=k_next)
    metrics = {"success": success, "block_to_target": dist}
    return state.replace(
      pipeline_state=d,
      obs=self._obs(d, k_obs),
      reward=reward,
      done=done,
      metrics=metrics,
      info=info,
    )

  def _push(self, d, info):
    """Displaces the block by ``info["push_offset"]`` (and stops it) at ``push_step``."""
    at = (info["step"] == self.config.push_step).astype(d.qpos.dtype)
    i, v = self._block_qpos, self._block_dof
    qpos = d.qpos.at[i : i + 2].add(at * info["push_offset"])
    qvel = d.qvel.at[v : v + 6].multiply(1.0 - at)
    return d.replace(qpos=qpos, qvel=qvel)

  # --------------------------------------------------------------------------- expert

  def _expert_plan(self, key, d, block_xy, block_yaw, half):
    """Per-episode randomness of the scripted expert, drawn at reset (kept in info)."""
    cfg = self.config
    k_dur, k_pre, k_lift, k_align, k_grasp, k_dx, k_b1, k_b2 = jax.random.split(key, 8)
    steps = jnp.asarray(PHASE_STEPS) * jax.random.uniform(
      k_dur, (len(PHASES),), minval=0.8, maxval=1.2
    )
    bulge = lambda k: (
      cfg.expert_path_scale * jnp.array([0.03, 0.03, 0.02]) * (jax.random.normal(k, (3,)))
    )
    return {
      "tcp0": d.site_xpos[self._idx.tcp_site],
      "rot0": d.site_xmat[self._idx.tcp_site],
      "block_xy": block_xy,
      "block_yaw": block_yaw,
      "block_half_z": half[2],
      "phase_end": jnp.cumsum(steps),  # [8] control steps
      "pre_height": jax.random.uniform(k_pre, (), minval=0.06, maxval=0.10),
      "lift_height": jax.random.uniform(k_lift, (), minval=0.07, maxval=0.11),
      "align_height": jax.random.uniform(k_align, (), minval=0.01, maxval=0.025),
      "grasp_depth": jax.random.uniform(k_grasp, (), minval=0.003, maxval=0.006),
      "grasp_dx": jax.random.uniform(k_dx, (), minval=-0.004, maxval=0.004),
      "bulge_approach": bulge(k_b1) + jnp.array([0.0, 0.0, 0.02]),
      "bulge_carry": bulge(k_b2) + jnp.array([0.0, 0.0, 0.02]),
    }

  def expert(self, state: State, key: jax.Array) -> jax.Array:
    """Scripted expert: waypoints + IK (DLS on MJX kinematics), min-jerk in between.

    Phases (durations drawn at reset): approach (min-jerk path with a random bulge to above
    the block), descend, grasp (close), lift, carry (bulged path to above the target
    fixture), align (just above the pocket), insert, release. After the grasp, the
    waypoints are poses of the *block*, turned into tcp poses through the block-in-hand
    transform measured in this state (closed loop on the grasp). Returns action [7].
    """
    chex.assert_shape(key, (2,))
    idx, cfg = self._idx, self.config
    d, info = state.pipeline_state, state.info
    ex = info["expert"]
    t = info["step"].astype(jnp.float32) + 1.0  # the action acts until the next step
    ends = ex["phase_end"]
    starts = jnp.concatenate([jnp.zeros(1), ends[:-1]])
    phase = jnp.clip(jnp.sum(t > ends), 0, len(PHASES) - 1)
    s = common.min_jerk((t - starts[phase]) / (ends[phase] - starts[phase]))

    # Grasp pose from the block's reset pose: the tool yaw equals the block yaw modulo 90
    # degrees, picked closest to the arm's heading (least wrist roll).
    bxy, hz = ex["block_xy"], ex["block_half_z"]
    heading = jnp.arctan2(bxy[1], bxy[0])
    yaw_g = heading + common.wrap_angle(ex["block_yaw"] - heading, math.pi / 2)
    rot_g = common.top_down(yaw_g)
    z_grasp = 2.0 * hz - self._pad_half - ex["grasp_depth"]
    p_grasp = jnp.concatenate([bxy, z_grasp[None]]) + rot_g[:, 0] * ex["grasp_dx"]
    p_pre = p_grasp + jnp.array([0.0, 0.0, 1.0]) * ex["pre_height"]

    # Block-in-hand transform, measured now; block waypoints -> tcp waypoints.
    tcp, rot_t = d.site_xpos[idx.tcp_site], d.site_xmat[idx.tcp_site]
    pb, rb = d.xpos[self._block_body], d.xmat[self._block_body]
    off_p, off_r = rot_t.T @ (pb - tcp), rot_t.T @ rb

    def tcp_for_block(pos, yaw):
      r_tcp = common.rot_z(yaw) @ off_r.T
      return pos - r_tcp @ off_p, r_tcp

    block_lift = jnp.concatenate([bxy, (hz + ex["lift_height"])[None]])
    p_lift, r_lift = tcp_for_block(block_lift, ex["block_yaw"])
    fixture = d.mocap_pos[self._fixture_mocap][info["target_fixture"]]
    f_yaw = jnp.arctan2(
      self._fixture_poses(d)[info["target_fixture"], 3],
      self._fixture_poses(d)[info["target_fixture"], 2],
    )
    block_yaw_now = common.yaw_of(rb)
    yaw_in = block_yaw_now + common.wrap_angle(f_yaw - block_yaw_now, math.pi / 2)
    z_align = cfg.wall_height + hz
    p_above, r_in = tcp_for_block(
      jnp.concatenate([fixture[:2], (z_align + ex["align_height"])[None]]), yaw_in
    )
    p_entry, _ = tcp_for_block(jnp.concatenate([fixture[:2], (z_align + 0.003)[None]]), yaw_in)
    p_seat, _ = tcp_for_block(jnp.concatenate([fixture[:2], (hz - 0.002)[None]]), yaw_in)
    p_away = p_seat + jnp.array([0.0, 0.0, 0.08])

    # (start, end) tcp pose and path bulge of each phase.
    p_start = jnp.stack([ex["tcp0"], p_pre, p_grasp, p_grasp, p_lift, p_above, p_entry, p_seat])
    p_end = jnp.stack([p_pre, p_grasp, p_grasp, p_lift, p_above, p_entry, p_seat, p_away])
    r_start = jnp.stack([ex["rot0"], rot_g, rot_g, rot_g, r_lift, r_in, r_in, r_in])
    r_end = jnp.stack([rot_g, rot_g, rot_g, r_lift, r_in, r_in, r_in, r_in])
    bulges = (
      jnp.zeros((len(PHASES), 3)).at[0].set(ex["bulge_approach"]).at[4].set(ex["bulge_carry"])
    )
    pos, mat = common.interp_pose(p_start[phase], r_start[phase], p_end[phase], r_end[phase], s)
    pos = pos + bulges[phase] * jnp.sin(math.pi * s)
    free = (phase == 0) | (phase == 4)
    pos = pos + free * cfg.expert_noise * jax.random.normal(key, (3,))

    # Gripper: open, close during "grasp", closed, open during "release" (min-jerk ramps).
    grip = jnp.where(phase < 2, -1.0, 1.0)
    grip = jnp.where(phase == 2, -1.0 + 2.0 * s, grip)
    grip = jnp.where(phase == 7, 1.0 - 2.0 * s, grip)

    q = self._ik(d.ctrl[idx.arm_ctrl], pos, mat)
    return self._q_to_action(q, grip)
