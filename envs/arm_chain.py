"""arm_chain: a CALVIN-style chain of five instructed subtasks at a tabletop.

The cfjax arm (6 DoF + parallel gripper) faces a red and a blue block (4 cm cubes at random
poses), a green zone marked on the table, a slider (a panel on a 10 cm rail, with a handle on
top) and a spring-loaded button. Each episode is a chain of 5 subtasks drawn uniformly from
the chains that are feasible from the episode's initial state (:func:`feasible_chains`), as
CALVIN draws its evaluation chains. ``info["instruction"]`` holds the current subtask's tokens
and switches to the next when it succeeds. A subtask that does not succeed within
``subtask_steps`` control steps ends the episode. ``info["completed"]`` (and
``metrics["completed"]``) counts the subtasks done in a row, 0-5: its mean is CALVIN's
average completed length (Avg. Len).

Subtasks (:data:`TASKS`; six kinds, nine instructions):
  lift the {red,blue} block                 the block's centre 5 cm above where it started
  place the {red,blue} block in the green zone   (after lifting it) the block's centre over
                                            the zone, resting on the table, gripper open
  stack the {red,blue} block on the {blue,red} block   (after lifting it) centred on the
                                            other block (xy 15 mm, z 6 mm), upright, released
  open the slider / close the slider        slider position > 80% / < 20% of its travel
  press the button                          button cap pushed down 9 mm (of 15)
A subtask is feasible when it makes sense in the symbolic state the chain has reached: a
lift needs an empty hand and nothing on the block; place and stack need that block in hand
(so they follow its lift), place an empty zone; open needs a closed slider and close an
open one; each subtask appears at most once per chain.

Observation [54]:
  [0:22]  arm (envs.common.ArmEnv._arm_obs)
  [22:34] red block: position [3], rotation first two columns [6], block - tcp [3]
  [34:46] blue block: the same
  [46]    slider position (m, 0 = closed)   [47:50] handle - tcp
  [50]    button position (m, 0 = up, negative = pressed)   [51:54] button cap - tcp
Action [7]: as arm_insert (6 normalised joint targets + gripper command).
Reward: 1 on the step the fifth subtask succeeds (the chain's success, latched in
  ``info/metrics["success"]``), else 0: the sparse terminal reward of docs/design.md §3.
Non-finite action or physics: as arm_insert (hold, ``failed``, done).
"""

from __future__ import annotations

import dataclasses
import math

from envs import common
from envs.chain_tasks import (  # noqa: F401  (the task algebra, part of this env's API)
  BLOCKS,
  BLOCK_HALF,
  KINDS,
  NUM_SUBTASKS,
  PHASES,
  PHASE_STEPS,
  Symbolic,
  TASKS,
  apply,
  feasible,
  feasible_chains,
  instruction_text,
)

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from brax.envs.base import State

mjx = common.mjx

XML = "arm_chain.xml"
# ----------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class ArmChainConfig:
  """arm_chain options (validated on construction). Lengths in metres, angles in radians.

  Attributes:
    subtask_steps: control steps each subtask may take; the episode's horizon is
      ``5 * subtask_steps``.
    control_hz, timestep, max_joint_speed, solver_iterations, ls_iterations, cone, physics:
      as arm_insert.
    home_tcp: tcp position of the home pose. init_qpos_noise: uniform +- on its joints.
    block_x_range: (low, high) of the blocks' x. block_y_band: (near, far) |y| of the blocks:
      one block is drawn at y in [near, far], the other at -y's band, the colours assigned
      at random (so they never overlap).
    block_yaw_range: block yaw uniform in [-range, range].
    slider_open_prob: probability that the slider starts open.
    zone_center, zone_half: the green zone (a square on the table).
    lift_height: a lift succeeds when the block rises this far above its start.
    stack_tolerance: (xy, z) tolerance of the stack test.
    slider_fraction: (open, close) thresholds as fractions of the slider's travel.
    press_depth: the press succeeds when the cap is this far down.
    obs_noise, action_noise: as arm_insert.
    expert_noise, expert_path_scale: the expert's free-motion tcp noise and path bulges.
  """

  subtask_steps: int = 50
  control_hz: float = 10.0
  timestep: float = 0.005
  max_joint_speed: float = math.pi
  solver_iterations: int = 6
  ls_iterations: int = 8
  cone: str = "pyramidal"
  physics: str = "auto"
  home_tcp: tuple = (0.30, 0.0, 0.25)
  init_qpos_noise: float = 0.02
  block_x_range: tuple = (0.30, 0.42)
  block_y_band: tuple = (0.04, 0.13)
  block_yaw_range: float = math.pi / 4
  slider_open_prob: float = 0.5
  zone_center: tuple = (0.30, -0.30)
  zone_half: float = 0.05
  lift_height: float = 0.05
  stack_tolerance: tuple = (0.015, 0.006)
  slider_fraction: tuple = (0.8, 0.2)
  press_depth: float = 0.009
  obs_noise: float = 0.0
  action_noise: float = 0.0
  expert_noise: float = 0.001
  expert_path_scale: float = 1.0

  def __post_init__(self):
    common.check_int("subtask_steps", self.subtask_steps, 1)
    common.check_arm_config(self)
    for name in ("block_x_range", "block_y_band", "zone_center", "stack_tolerance"):
      common.check_vec(name, getattr(self, name), 2)
    if not self.block_x_range[0] <= self.block_x_range[1]:
      raise ValueError(
        f"block_x_range must be (low, high) with low <= high, got {self.block_x_range}"
      )
    if not 2 * BLOCK_HALF * 1.5 <= 2 * self.block_y_band[0] <= 2 * self.block_y_band[1]:
      raise ValueError(
        f"block_y_band must be (near, far) with {1.5 * BLOCK_HALF} <= near <= far (the two "
        f"blocks stay apart), got {self.block_y_band}"
      )
    if not 0.0 <= self.slider_open_prob <= 1.0:
      raise ValueError(f"slider_open_prob must be in [0, 1], got {self.slider_open_prob!r}")
    if not 0.0 < self.slider_fraction[1] < self.slider_fraction[0] < 1.0:
      raise ValueError(
        f"slider_fraction must be (open, close) with 0 < close < open < 1, got "
        f"{self.slider_fraction}"
      )
    for name in ("zone_half", "lift_height", "press_depth"):
      common.check_positive(name, getattr(self, name))
    if self.press_depth >= 0.015:
      raise ValueError(f"press_depth must be < 0.015 (the button's travel), got {self.press_depth}")
    for name in (
      "init_qpos_noise",
      "block_yaw_range",
      "obs_noise",
      "action_noise",
      "expert_noise",
      "expert_path_scale",
    ):
      common.check_positive(name, getattr(self, name), allow_zero=True)


def default_config() -> ArmChainConfig:
  return ArmChainConfig()


# ----------------------------------------------------------------------------- the env


class ArmChain(common.ArmEnv):
  """The arm_chain task (Brax ``Env``; unbatched, pure)."""

  name = "arm_chain"
  vocab_size = len(common.VOCAB)

  def __init__(self, config: ArmChainConfig | None = None, **overrides):
    config = common.replace_config(config or default_config(), overrides)
    self.config = config
    mj_model = mujoco.MjModel.from_xml_path(f"{common.ASSET_DIR}/{XML}")
    common.set_solver(mj_model, config)
    self._init_model(mj_model, config, NUM_SUBTASKS * config.subtask_steps)
    heading = math.atan2(config.home_tcp[1], config.home_tcp[0])
    self._home_q = common.ik_numpy(
      mj_model,
      self._idx,
      np.asarray(config.home_tcp),
      np.asarray(common.top_down(heading)),
      np.array([heading, 0.3, 1.2, 0.0, 1.5, 0.0]),
    )
    obj = lambda t, n: mujoco.mj_name2id(mj_model, t, n)  # noqa: E731
    body, joint, geom = (
      mujoco.mjtObj.mjOBJ_BODY,
      mujoco.mjtObj.mjOBJ_JOINT,
      mujoco.mjtObj.mjOBJ_GEOM,
    )
    self._block_body = np.array([obj(body, f"{c}_block") for c in BLOCKS])
    self._block_qpos = np.array(
      [int(mj_model.jnt_qposadr[obj(joint, f"{c}_block")]) for c in BLOCKS]
    )
    self._slider_qpos = int(mj_model.jnt_qposadr[obj(joint, "slider")])
    self._button_qpos = int(mj_model.jnt_qposadr[obj(joint, "button")])
    self._handle_geom = obj(geom, "handle")
    self._cap_geom = obj(geom, "button_cap")
    self._slider_travel = float(mj_model.jnt_range[obj(joint, "slider"), 1])
    self._slider_y0 = float(mj_model.body_pos[obj(body, "slider")][1])
    self._pad_half = float(mj_model.geom_size[obj(geom, "pad_left"), 2])
    self._instructions = np.stack([common.tokenize(instruction_text(i)) for i in range(len(TASKS))])
    self._kind = np.array([KINDS.index(k) for k, _, _ in TASKS], np.int32)
    self._block = np.array([max(b, 0) for _, b, _ in TASKS], np.int32)
    self._other = np.array([max(o, 0) for _, _, o in TASKS], np.int32)
    chains = [feasible_chains(False), feasible_chains(True)]
    self._num_chains = np.array([len(c) for c in chains], np.int32)
    width = max(self._num_chains)
    self._chains = np.stack([np.pad(c, ((0, width - len(c)), (0, 0)), mode="edge") for c in chains])
    self._phase_steps = np.array([PHASE_STEPS[k] for k in KINDS], np.float32)  # [6, 4]

  @property
  def observation_size(self) -> int:
    return 54

  @property
  def num_subtasks(self) -> int:
    return NUM_SUBTASKS

  # --------------------------------------------------------------------------- state

  @staticmethod
  def _current(info, subtask=None):
    """``(k, task)``: the index of the subtask in force (the last once all are done) and its
    task (an index into :data:`TASKS`); ``subtask`` defaults to ``info["subtask"]``."""
    k = jnp.minimum(info["subtask"] if subtask is None else subtask, NUM_SUBTASKS - 1)
    return k, info["chain"][k]

  def _blocks(self, d):
    """(positions [2, 3], rotations [2, 3, 3]) of the red and blue blocks."""
    return d.xpos[self._block_body], d.xmat[self._block_body]

  def _obs(self, d, key):
    tcp = d.site_xpos[self._idx.tcp_site]
    pos, rot = self._blocks(d)
    blocks = [jnp.concatenate([pos[i], rot[i][:, 0], rot[i][:, 1], pos[i] - tcp]) for i in range(2)]
    obs = jnp.concatenate(
      [
        self._arm_obs(d),
        *blocks,
        d.qpos[self._slider_qpos][None],
        d.geom_xpos[self._handle_geom] - tcp,
        d.qpos[self._button_qpos][None],
        d.geom_xpos[self._cap_geom] - tcp,
      ]
    )
    if self.config.obs_noise > 0:
      obs = obs + self.config.obs_noise * jax.random.normal(key, obs.shape)
    return obs

  def _snapshot(self, d, step):
    """Where the scene is when a subtask starts (what the expert plans that subtask from)."""
    tcp, rot_t = d.site_xpos[self._idx.tcp_site], d.site_xmat[self._idx.tcp_site]
    pos, rot = self._blocks(d)
    yaw = jax.vmap(common.yaw_of)(rot)
    return {
      "t0": step,
      "tcp": tcp,
      "rot": rot_t,
      "blocks": jnp.concatenate([pos, yaw[:, None]], -1),  # [2, 4] x, y, z, yaw
      "handle": d.geom_xpos[self._handle_geom],
      # Each block's pose in the tool frame (the held block's is the grasp).
      "hand_pos": jax.vmap(lambda p: rot_t.T @ (p - tcp))(pos),
      "hand_rot": jax.vmap(lambda r: rot_t.T @ r)(rot),
    }

  def _subtask_done(self, d, info):
    """bool[]: the current subtask's success test (DESIGN of each in the module docstring)."""
    cfg = self.config
    _, task = self._current(info)
    x, y = jnp.asarray(self._block)[task], jnp.asarray(self._other)[task]
    pos, rot = self._blocks(d)
    start = info["subtask_start"]["blocks"]
    opening = jnp.sum(d.qpos[self._idx.finger_qpos]) / (2 * common.FINGER_OPEN)
    released = opening > 0.75
    upright = rot[x][2, 2] > math.cos(math.radians(10.0))
    zone = jnp.asarray(cfg.zone_center)
    lifted = pos[x, 2] > start[x, 2] + cfg.lift_height
    placed = (
      jnp.all(jnp.abs(pos[x, :2] - zone) < cfg.zone_half)
      & (pos[x, 2] < BLOCK_HALF + 0.005)
      & released
    )
    stacked = (
      (jnp.linalg.norm(pos[x, :2] - pos[y, :2]) < cfg.stack_tolerance[0])
      & (jnp.abs(pos[x, 2] - pos[y, 2] - 2 * BLOCK_HALF) < cfg.stack_tolerance[1])
      & upright
      & released
    )
    q_slider = d.qpos[self._slider_qpos]
    opened = q_slider > cfg.slider_fraction[0] * self._slider_travel
    closed = q_slider < cfg.slider_fraction[1] * self._slider_travel
    pressed = d.qpos[self._button_qpos] < -cfg.press_depth
    tests = jnp.stack([lifted, placed, stacked, opened, closed, pressed])
    return tests[jnp.asarray(self._kind)[task]]

  # --------------------------------------------------------------------------- interface

  def reset(self, rng: jax.Array) -> State:
    """rng [2] -> State: random arm pose, block poses, slider state, chain and expert plan."""
    chex.assert_shape(rng, (2,))
    cfg, idx = self.config, self._idx
    k_q, k_x, k_y, k_side, k_yaw, k_open, k_chain, k_exp, k_obs, k_next = jax.random.split(rng, 10)
    q0 = jnp.asarray(self._home_q) + jax.random.uniform(
      k_q, (common.NUM_ARM_JOINTS,), minval=-cfg.init_qpos_noise, maxval=cfg.init_qpos_noise
    )
    bx = jax.random.uniform(k_x, (2,), minval=cfg.block_x_range[0], maxval=cfg.block_x_range[1])
    by = jax.random.uniform(k_y, (2,), minval=cfg.block_y_band[0], maxval=cfg.block_y_band[1])
    side = jnp.where(jax.random.bernoulli(k_side), 1.0, -1.0)
    by = by * jnp.stack([side, -side])  # red on one side of y = 0, blue on the other
    yaw = jax.random.uniform(k_yaw, (2,), minval=-cfg.block_yaw_range, maxval=cfg.block_yaw_range)
    slider_open = jax.random.bernoulli(k_open, cfg.slider_open_prob).astype(jnp.int32)
    chain_id = jax.random.randint(k_chain, (), 0, jnp.asarray(self._num_chains)[slider_open])
    chain = jnp.asarray(self._chains)[slider_open, chain_id]

    d = mjx.make_data(self._mjx_model)
    qpos = d.qpos.at[idx.arm_qpos].set(q0).at[idx.finger_qpos].set(common.FINGER_OPEN)
    for i in range(2):
      quat = jnp.array([jnp.cos(yaw[i] / 2), 0.0, 0.0, jnp.sin(yaw[i] / 2)])
      block = jnp.concatenate([jnp.stack([bx[i], by[i], BLOCK_HALF]), quat])
      qpos = qpos.at[self._block_qpos[i] : self._block_qpos[i] + 7].set(block)
    qpos = qpos.at[self._slider_qpos].set(slider_open * self._slider_travel)
    ctrl = common.action_to_ctrl(idx, self._mj_model.nu, self._q_to_action(q0, -1.0))
    d = mjx.kinematics(self._mjx_model, d.replace(qpos=qpos, ctrl=ctrl))

    step = jnp.zeros((), jnp.int32)
    info = {
      "instruction": jnp.asarray(self._instructions)[chain[0]],
      "chain": chain,
      "subtask": jnp.zeros((), jnp.int32),
      "completed": jnp.zeros(()),
      "success": jnp.zeros(()),
      "failed": jnp.zeros(()),
      "step": step,
      "subtask_start": self._snapshot(d, step),
      "expert": self._expert_plan(k_exp),
      "rng": k_next,
    }
    metrics = {"success": jnp.zeros(()), "completed": jnp.zeros(())}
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
    d, _, ok = self._guarded_step(state.pipeline_state, action, k_act, cfg.action_noise)
    failed = jnp.maximum(info["failed"], 1.0 - ok.astype(jnp.float32))
    step = info["step"] + 1
    running = (state.done == 0) & (failed == 0)
    advance = running & self._subtask_done(d, info)
    completed = info["completed"] + advance
    subtask = info["subtask"] + advance.astype(jnp.int32)
    success = jnp.maximum(info["success"], (completed >= NUM_SUBTASKS).astype(jnp.float32))
    start = common.tree_where(advance, self._snapshot(d, step), info["subtask_start"])
    timed_out = step - start["t0"] >= cfg.subtask_steps
    done = (timed_out | (success > 0) | (failed > 0) | (state.done > 0)).astype(jnp.float32)
    _, task = self._current(info, subtask)
    info.update(
      instruction=jnp.asarray(self._instructions)[task],
      subtask=subtask,
      completed=completed,
      success=success,
      failed=failed,
      step=step,
      subtask_start=start,
      rng=k_next,
    )
    return state.replace(
      pipeline_state=d,
      obs=self._obs(d, k_obs),
      reward=success - state.info["success"],
      done=done,
      metrics={"success": success, "completed": completed},
      info=info,
    )

  # --------------------------------------------------------------------------- expert

  def _expert_plan(self, key):
    """Per-episode randomness of the scripted expert, one draw per subtask (kept in info)."""
    cfg = self.config
    k_dur, k_pre, k_lift, k_depth, k_zone, k_bulge = jax.random.split(key, 6)
    n = NUM_SUBTASKS
    return {
      "duration_scale": jax.random.uniform(k_dur, (n, 4), minval=0.8, maxval=1.2),
      "pre_height": jax.random.uniform(k_pre, (n,), minval=0.05, maxval=0.08),
      "lift_height": jax.random.uniform(k_lift, (n,), minval=0.08, maxval=0.11),
      "grasp_depth": jax.random.uniform(k_depth, (n,), minval=0.003, maxval=0.006),
      "zone_offset": jax.random.uniform(k_zone, (n, 2), minval=-0.015, maxval=0.015),
      "bulge": cfg.expert_path_scale
      * jnp.array([0.03, 0.03, 0.015])
      * jax.random.normal(k_bulge, (n, 3))
      + jnp.array([0.0, 0.0, 0.04]),
    }

  def _waypoints(self, d, info):
    """Start and end tcp poses and gripper commands of the 4 phases of every kind.

    Returns ``(p0 [6, 4, 3], p1 [6, 4, 3], r0 [6, 4, 3, 3], r1 [6, 4, 3, 3], g0 [6, 4],
    g1 [6, 4])`` for the current subtask's objects.
    """
    ex, start = info["expert"], info["subtask_start"]
    k, task = self._current(info)
    x, y = jnp.asarray(self._block)[task], jnp.asarray(self._other)[task]
    tcp0, rot0 = start["tcp"], start["rot"]
    up = jnp.array([0.0, 0.0, 1.0])

    # lift: grasp the block where it was at the subtask's start (top down, yaw = its yaw
    # modulo 90 degrees closest to the arm's heading).
    bx = start["blocks"][x]
    heading = jnp.arctan2(bx[1], bx[0])
    rot_g = common.top_down(heading + common.wrap_angle(bx[3] - heading, math.pi / 2))
    p_grasp = bx[:3] + up * (BLOCK_HALF - self._pad_half - ex["grasp_depth"][k])
    p_pre = p_grasp + up * ex["pre_height"][k]
    p_lift = p_grasp + up * ex["lift_height"][k]
    lift = (
      [tcp0, p_pre, p_grasp, p_grasp],
      [p_pre, p_grasp, p_grasp, p_lift],
      [rot0, rot_g, rot_g, rot_g],
      [rot_g] * 4,
      [-1.0, -1.0, -1.0, 1.0],
      [-1.0, -1.0, 1.0, 1.0],
    )

    # place / stack: the held block to a pose, through the grasp seen at the subtask's
    # start (the block was just lifted); then release and retreat straight up.
    off_p, off_r = start["hand_pos"][x], start["hand_rot"][x]

    def tcp_for_block(pos, yaw):
      r_tcp = common.rot_z(yaw) @ off_r.T
      return pos - r_tcp @ off_p, r_tcp

    def put_down(target, yaw):
      p_above, r_put = tcp_for_block(target + up * (ex["pre_height"][k] + 0.02), yaw)
      p_low, _ = tcp_for_block(target + up * 0.003, yaw)
      p_away = p_low + up * 0.06
      return (
        [tcp0, p_above, p_low, p_low],
        [p_above, p_low, p_low, p_away],
        [rot0, r_put, r_put, r_put],
        [r_put] * 4,
        [1.0, 1.0, 1.0, -1.0],
        [1.0, 1.0, -1.0, -1.0],
      )

    zone = jnp.asarray(self.config.zone_center) + ex["zone_offset"][k]
    place = put_down(jnp.concatenate([zone, jnp.array([BLOCK_HALF])]), bx[3])
    by = start["blocks"][y]
    stack = put_down(
      by[:3] + up * 2 * BLOCK_HALF, bx[3] + common.wrap_angle(by[3] - bx[3], math.pi / 2)
    )

    # open / close: the closed gripper beside the handle at its height, pushed along the rail.
    handle = start["handle"]
    rot_p = common.top_down(jnp.zeros(()))  # closing direction = world y: pads face the rail
    reach = 0.008 + 0.012  # handle half width + closed pads' half width along y
    y_open = self._slider_y0 + self._slider_travel

    def push(sign, y_end):
      # 5 mm below the handle's centre: the pads (3 cm tall) still cover it if the arm lags.
      side = handle + jnp.array([0.0, -sign * (reach + 0.012), -0.005])
      above = side + up * ex["pre_height"][k]
      end = jnp.array([handle[0], y_end - sign * reach + sign * 0.03, side[2]])
      away = end + jnp.array([0.0, -sign * 0.01, 0.07])
      return (
        [tcp0, above, side, end],
        [above, side, end, away],
        [rot0, rot_p, rot_p, rot_p],
        [rot_p] * 4,
        [1.0] * 4,
        [1.0] * 4,
      )

    opening = push(1.0, y_open)
    closing = push(-1.0, self._slider_y0)

    # press: the closed gripper onto the cap, down past the press depth, hold, back up.
    cap = d.geom_xpos[self._cap_geom] - up * d.qpos[self._button_qpos]  # the cap at rest
    rot_b = common.top_down(jnp.arctan2(cap[1], cap[0]))
    top = cap[2] + 0.005 + self._pad_half
    p_up = jnp.stack([cap[0], cap[1], top + ex["pre_height"][k]])
    p_down = jnp.stack([cap[0], cap[1], top - 0.02])
    press = (
      [tcp0, p_up, p_down, p_down],
      [p_up, p_down, p_down, p_up],
      [rot0, rot_b, rot_b, rot_b],
      [rot_b] * 4,
      [1.0] * 4,
      [1.0] * 4,
    )
    kinds = (lift, place, stack, opening, closing, press)
    return tuple(
      jnp.stack([jnp.stack([jnp.asarray(v) for v in kind[j]]) for kind in kinds]) for j in range(6)
    )

  def expert(self, state: State, key: jax.Array) -> jax.Array:
    """Scripted expert: per subtask 4 phases of min-jerk waypoints + IK (as arm_insert's).

    The current subtask's kind picks the phase table (:data:`PHASES`); its waypoints come
    from the scene at the subtask's start (``info["subtask_start"]``) and its durations,
    heights and path bulge from ``info["expert"]``. Returns action [7].
    """
    chex.assert_shape(key, (2,))
    idx, cfg = self._idx, self.config
    d, info = state.pipeline_state, state.info
    ex = info["expert"]
    k, task = self._current(info)
    kind = jnp.asarray(self._kind)[task]
    t = (info["step"] - info["subtask_start"]["t0"]).astype(jnp.float32) + 1.0
    ends = jnp.cumsum(jnp.asarray(self._phase_steps)[kind] * ex["duration_scale"][k])
    starts = jnp.concatenate([jnp.zeros(1), ends[:-1]])
    phase = jnp.clip(jnp.sum(t > ends), 0, 3)
    s = common.min_jerk((t - starts[phase]) / (ends[phase] - starts[phase]))

    p0, p1, r0, r1, g0, g1 = (w[kind, phase] for w in self._waypoints(d, info))
    pos, mat = common.interp_pose(p0, r0, p1, r1, s)
    pos = pos + (phase == 0) * (ex["bulge"][k] * jnp.sin(math.pi * s))
    pos = pos + (phase == 0) * cfg.expert_noise * jax.random.normal(key, (3,))
    grip = g0 + (g1 - g0) * s
    q = self._ik(d.ctrl[idx.arm_ctrl], pos, mat)
    return self._q_to_action(q, grip)
