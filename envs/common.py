"""Shared pieces of the cfjax arm environments: vocabulary, the arm, IK, interpolation.

The arm (``arm.xml``) has 6 hinge joints (qpos[0:6]) and two slide fingers (qpos[6:8]), each
driven by a position servo. The policy action is ``[A] = [7]``:

* ``action[0:6]``: joint-position targets, normalised to [-1, 1] over each joint's range
  (``-1`` = lower limit, ``+1`` = upper limit), clipped;
* ``action[6]``: gripper command in [-1, 1]; ``-1`` fully open (each finger 4 cm out),
  ``+1`` fully closed (both finger targets at 0, squeezing whatever is between them).

Everything here that runs per step is pure JAX, written for one environment and vmapped by
the caller.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Any, Sequence

import cfjax  # noqa: F401  (sets the CPU XLA flag before jax is imported)
from cfjax import _platform

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

mjx = _platform.import_mjx()  # before brax, which imports mjx itself (and would chatter)

from brax.envs import base as brax_base  # noqa: E402

from envs import host_physics  # noqa: E402
from envs.rotations import (  # noqa: E402,F401  (the experts' rotations, as common.*)
  interp_pose,
  mat_to_quat,
  min_jerk,
  quat_to_mat,
  rot_z,
  slerp,
  top_down,
  wrap_angle,
  yaw_of,
)

ASSET_DIR = os.path.dirname(os.path.abspath(__file__))

# One vocabulary shared by every cfjax env, so that token ids mean the same thing everywhere.
# Words are only ever appended. An env's ``vocab`` is the prefix that holds its words (its
# policy's embedding table has that many rows), so adding an env's words never changes the
# networks (or checkpoints) of the envs before it.
VOCAB: tuple[str, ...] = (
  "<pad>",
  "insert",
  "the",
  "block",
  "into",
  "red",
  "green",
  "blue",
  "fixture",
  "reach",
  "target",
  # arm_chain
  "lift",
  "place",
  "in",
  "zone",
  "stack",
  "on",
  "open",
  "close",
  "slider",
  "press",
  "button",
)
BASE_VOCAB_SIZE = 11  # arm_reach and arm_insert use VOCAB[:11]
INSTRUCTION_LENGTH = 8
PAD_ID = 0

NUM_ARM_JOINTS = 6
ARM_JOINTS = ("base_yaw", "shoulder", "elbow", "forearm_roll", "wrist_pitch", "tool_roll")
FINGER_JOINTS = ("finger_left", "finger_right")
FINGER_OPEN = 0.04  # finger slide target (m) at gripper command -1
ACTION_SIZE = NUM_ARM_JOINTS + 1
TCP_SITE = "tcp"


def tokenize(text: str, length: int = INSTRUCTION_LENGTH) -> np.ndarray:
  """Token ids of a whitespace-separated instruction, right-padded with ``<pad>`` (id 0).

  Returns:
    int32 [length].
  """
  words = text.lower().split()
  unknown = [w for w in words if w not in VOCAB]
  if unknown:
    raise ValueError(f"instruction words {unknown} are not in the vocabulary {VOCAB}")
  if len(words) > length:
    raise ValueError(f"instruction {text!r} has {len(words)} words; at most {length} fit")
  ids = [VOCAB.index(w) for w in words] + [PAD_ID] * (length - len(words))
  return np.asarray(ids, np.int32)


def detokenize(ids: Sequence[int]) -> str:
  """Inverse of :func:`tokenize` (drops padding)."""
  return " ".join(VOCAB[int(i)] for i in ids if int(i) != PAD_ID)


# ----------------------------------------------------------------------------- config checks


def check_positive(name: str, value: float, allow_zero: bool = False):
  ok = value >= 0 if allow_zero else value > 0
  if not (
    isinstance(value, (int, float)) and not isinstance(value, bool) and ok and math.isfinite(value)
  ):
    bound = ">= 0" if allow_zero else "> 0"
    raise ValueError(f"{name} must be a finite number {bound}, got {value!r}")


def check_int(name: str, value: int, minimum: int):
  if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
    raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")


def check_vec(name: str, value, size: int):
  if len(tuple(value)) != size or not all(math.isfinite(float(v)) for v in value):
    raise ValueError(f"{name} must be {size} finite numbers, got {value!r}")


def substeps_for(timestep: float, control_hz: float) -> int:
  """Physics substeps per control step; raises unless they divide the control period."""
  n = 1.0 / (control_hz * timestep)
  if abs(n - round(n)) > 1e-6 or round(n) < 1:
    raise ValueError(
      f"timestep={timestep} must divide the control period 1/control_hz={1 / control_hz} "
      "into a whole number of substeps"
    )
  return int(round(n))


CONES = {"pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL, "elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC}


def check_arm_config(config) -> None:
  """The fields every arm env config has: ``control_hz``, ``timestep`` (dividing the control
  period), ``max_joint_speed`` (>= 0), the solver's (:func:`check_solver`), ``home_tcp`` and
  ``physics`` (one of :data:`envs.host_physics.PHYSICS`)."""
  host_physics.check_physics(config.physics)
  check_positive("control_hz", config.control_hz)
  check_positive("timestep", config.timestep)
  check_positive("max_joint_speed", config.max_joint_speed, allow_zero=True)
  check_solver(config)
  substeps_for(config.timestep, config.control_hz)
  check_vec("home_tcp", config.home_tcp, 3)


def check_solver(config) -> None:
  """The solver fields every arm env config has: ``solver_iterations`` and ``ls_iterations``
  (ints >= 1) and ``cone`` (a key of :data:`CONES`)."""
  check_int("solver_iterations", config.solver_iterations, 1)
  check_int("ls_iterations", config.ls_iterations, 1)
  if config.cone not in CONES:
    raise ValueError(f"cone must be one of {sorted(CONES)}, got {config.cone!r}")


def set_solver(mj_model: mujoco.MjModel, config) -> None:
  """Writes the config's solver settings into ``mj_model.opt`` (before ``mjx.put_model``)."""
  mj_model.opt.iterations = int(config.solver_iterations)
  mj_model.opt.ls_iterations = int(config.ls_iterations)
  mj_model.opt.cone = CONES[config.cone]


def replace_config(config, overrides: dict):
  """``dataclasses.replace`` that names the allowed fields when an override is unknown."""
  names = [f.name for f in dataclasses.fields(config)]
  unknown = sorted(set(overrides) - set(names))
  if unknown:
    raise ValueError(f"unknown override(s) {unknown} for {type(config).__name__}; allowed: {names}")
  return dataclasses.replace(config, **overrides)


# ----------------------------------------------------------------------------- the arm


@dataclasses.dataclass(frozen=True)
class ArmIndex:
  """Static indices of the arm inside a compiled model."""

  arm_qpos: np.ndarray  # [6]
  arm_dof: np.ndarray  # [6]
  finger_qpos: np.ndarray  # [2]
  arm_ctrl: np.ndarray  # [6]
  finger_ctrl: np.ndarray  # [2]
  joint_low: np.ndarray  # [6] joint (and arm ctrl) lower limits
  joint_high: np.ndarray  # [6]
  tcp_site: int


def arm_index(m: mujoco.MjModel) -> ArmIndex:
  jid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in ARM_JOINTS]
  fid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in FINGER_JOINTS]
  aid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in ARM_JOINTS]
  gid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in FINGER_JOINTS]
  if min(jid + fid + aid + gid) < 0:
    raise ValueError("model is missing arm joints/actuators from arm.xml")
  low, high = m.jnt_range[jid, 0].copy(), m.jnt_range[jid, 1].copy()
  if not (
    np.allclose(m.actuator_ctrlrange[aid, 0], low)
    and np.allclose(m.actuator_ctrlrange[aid, 1], high)
  ):
    raise ValueError("arm actuator ctrlrange must equal the joint ranges")
  return ArmIndex(
    arm_qpos=m.jnt_qposadr[jid].copy(),
    arm_dof=m.jnt_dofadr[jid].copy(),
    finger_qpos=m.jnt_qposadr[fid].copy(),
    arm_ctrl=np.asarray(aid),
    finger_ctrl=np.asarray(gid),
    joint_low=low,
    joint_high=high,
    tcp_site=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, TCP_SITE),
  )


def normalise_q(idx: ArmIndex, q: jax.Array) -> jax.Array:
  """Joint angles [6] -> [-1, 1] over the joint ranges."""
  low, high = jnp.asarray(idx.joint_low), jnp.asarray(idx.joint_high)
  return 2.0 * (q - low) / (high - low) - 1.0


def denormalise_q(idx: ArmIndex, a: jax.Array) -> jax.Array:
  """[-1, 1] -> joint angles [6] (no clipping here)."""
  low, high = jnp.asarray(idx.joint_low), jnp.asarray(idx.joint_high)
  return low + (a + 1.0) * 0.5 * (high - low)


def action_to_ctrl(idx: ArmIndex, nu: int, action: jax.Array) -> jax.Array:
  """Clipped action [7] -> actuator controls [nu]."""
  chex.assert_shape(action, (ACTION_SIZE,))
  a = jnp.clip(action, -1.0, 1.0)
  ctrl = jnp.zeros(nu)
  ctrl = ctrl.at[idx.arm_ctrl].set(denormalise_q(idx, a[:NUM_ARM_JOINTS]))
  finger = FINGER_OPEN * 0.5 * (1.0 - a[NUM_ARM_JOINTS])
  return ctrl.at[idx.finger_ctrl].set(finger)


def ik_numpy(
  m: mujoco.MjModel, idx: ArmIndex, pos, mat, q0, iters: int = 200, damping: float = 1e-3
) -> np.ndarray:
  """Damped least-squares IK in C MuJoCo (construction-time use: home poses).

  Returns:
    q [6] with the tcp at (pos [3], mat [3, 3]); raises if it does not converge to 1e-6.
  """
  d = mujoco.MjData(m)
  q = np.asarray(q0, np.float64).copy()
  jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
  mat = np.asarray(mat, np.float64)
  for _ in range(iters):
    d.qpos[idx.arm_qpos] = q
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    p = d.site_xpos[idx.tcp_site]
    r = d.site_xmat[idx.tcp_site].reshape(3, 3)
    err = np.concatenate([pos - p, 0.5 * sum(np.cross(r[:, i], mat[:, i]) for i in range(3))])
    if np.linalg.norm(err) < 1e-9:
      break
    mujoco.mj_jacSite(m, d, jacp, jacr, idx.tcp_site)
    jac = np.concatenate([jacp, jacr])[:, idx.arm_dof]
    dq = jac.T @ np.linalg.solve(jac @ jac.T + damping**2 * np.eye(6), err)
    q = np.clip(q + dq, idx.joint_low, idx.joint_high)
  if np.linalg.norm(err) > 1e-6:
    raise ValueError(f"home pose {pos} is unreachable (IK residual {np.linalg.norm(err):.2e})")
  return q


def make_ik(mx, idx: ArmIndex, iterations: int = 6, damping: float = 1e-2, rot_weight: float = 0.2):
  """Returns ``(ik, tcp_pose, tcp_jacobian)``: damped least-squares IK on MJX kinematics.

  ``ik(q_init [6], pos [3], mat [3, 3]) -> q [6]`` runs ``iterations`` steps of
  ``dq = J^T (J J^T + damping^2 I)^-1 e`` on the weighted 6-D tcp pose error
  ``e = [pos - p(q); rot_weight * 0.5 * sum_i R(q)_i x mat_i]`` (``rot_weight`` metres per
  radian), clipped to the joint limits after every step.
  ``tcp_pose(q) -> (p [3], R [3, 3])``; ``tcp_jacobian(q) -> (p, R, J [6, 6])`` with
  ``J = [J_p; J_r]`` (unweighted) from ``mjx.kinematics``' joint axes and anchors,
  ``J_p[:, j] = axis_j x (p - anchor_j)``, ``J_r[:, j] = axis_j``: what ``mj_jacSite``
  computes for hinge joints in a serial chain (tested against it).

  Why not ``jax.jacfwd`` through ``mjx.kinematics``: same Jacobian, but it compiled much
  slower on XLA:CPU (docs/envs.md), a cost every expert-using test and demo script would pay;
  at run time both cost about the same.

  ``mx`` is the MJX model of the arm alone (``arm.xml``; the tasks keep the arm's joints first
  and its base at the origin, so these kinematics are theirs, and the IK never traces the
  task's other bodies).
  """
  arm_qpos = jnp.asarray(idx.arm_qpos)
  arm_jnt = np.arange(NUM_ARM_JOINTS)  # arm.xml: the six arm joints come first
  low, high = jnp.asarray(idx.joint_low), jnp.asarray(idx.joint_high)
  d0 = mjx.make_data(mx)
  weight = jnp.array([1.0, 1.0, 1.0, rot_weight, rot_weight, rot_weight])

  def kin(q):
    return mjx.kinematics(mx, d0.replace(qpos=d0.qpos.at[arm_qpos].set(q)))

  def tcp_pose(q):
    d = kin(q)
    return d.site_xpos[idx.tcp_site], d.site_xmat[idx.tcp_site]

  def tcp_jacobian(q):
    d = kin(q)
    p, r = d.site_xpos[idx.tcp_site], d.site_xmat[idx.tcp_site]
    axis, anchor = d.xaxis[arm_jnt], d.xanchor[arm_jnt]
    return p, r, jnp.concatenate([jnp.cross(axis, p - anchor).T, axis.T])

  def ik(q_init, pos, mat):
    chex.assert_shape([q_init, pos, mat], [(NUM_ARM_JOINTS,), (3,), (3, 3)])

    def body(_, q):
      p, r, jac = tcp_jacobian(q)
      rot = 0.5 * (
        jnp.cross(r[:, 0], mat[:, 0])
        + jnp.cross(r[:, 1], mat[:, 1])
        + jnp.cross(r[:, 2], mat[:, 2])
      )
      e = jnp.concatenate([pos - p, rot]) * weight
      jac = jac * weight[:, None]
      dq = jac.T @ jnp.linalg.solve(jac @ jac.T + damping**2 * jnp.eye(6), e)
      return jnp.clip(q + dq, low, high)

    return jax.lax.fori_loop(0, iterations, body, q_init)

  return ik, tcp_pose, tcp_jacobian


# ----------------------------------------------------------------------------- env base


class ArmEnv(brax_base.Env):
  """Base class of the arm tasks: model loading, action mapping, guarded physics step.

  Subclasses set ``self._mj_model`` (via :meth:`_init_model`) and implement ``reset``,
  ``step``, ``expert``. The env is unbatched and pure; vmap it to batch.
  """

  name: str = "arm"

  def _init_model(self, mj_model: mujoco.MjModel, config, horizon: int):
    """Sets up the model from the config's arm fields (:func:`check_arm_config`): its
    ``timestep``, ``control_hz``, ``max_joint_speed`` and ``physics``; ``horizon`` in control
    steps."""
    timestep, control_hz = config.timestep, config.control_hz
    max_joint_speed, physics = config.max_joint_speed, config.physics
    mj_model.opt.timestep = timestep
    self._max_joint_speed = float(max_joint_speed)
    self._mj_model = mj_model
    self._mjx_model = mjx.put_model(mj_model, impl="jax")
    self._idx = arm_index(mj_model)
    self._n_substeps = substeps_for(timestep, control_hz)
    self._physics_backend = host_physics.resolve(physics)
    self._host = None
    if self._physics_backend == "mujoco":
      host_physics.warn_if_off_cpu()
      self._host = host_physics.HostPhysics(mj_model, self._n_substeps)
    self._control_hz = float(control_hz)
    self._horizon = int(horizon)
    arm = mujoco.MjModel.from_xml_path(f"{ASSET_DIR}/arm.xml")
    arm_idx = arm_index(arm)
    if not (
      np.array_equal(arm_idx.arm_qpos, self._idx.arm_qpos)
      and np.array_equal(arm_idx.arm_qpos, np.arange(NUM_ARM_JOINTS))
    ):
      raise ValueError("the task model must keep the arm's joints first (qpos[0:6])")
    self._ik_model, self._ik_index = mjx.put_model(arm, impl="jax"), arm_idx
    self._ik, self._tcp_pose, _ = make_ik(self._ik_model, arm_idx)

  # -- the interface of docs/interfaces.md
  @property
  def backend(self) -> str:
    """The physics that steps this env: ``"mjx"`` (in the jitted program) or ``"mujoco"``
    (C MuJoCo through a host callback, :mod:`envs.host_physics`); the config's ``physics``
    with ``auto`` resolved."""
    return self._physics_backend

  @property
  def action_size(self) -> int:
    return ACTION_SIZE

  @property
  def horizon(self) -> int:
    """Control steps per episode."""
    return self._horizon

  @property
  def residual_obs_index(self) -> tuple[int, ...]:
    """Per action dim, the observation entry holding the same quantity in the same units
    (the normalised joint positions ``obs[0:6]`` for the six joint targets; -1 for the
    gripper command): what ``cfjax.networks.NetworkConfig.residual_obs_index`` needs to
    predict joint targets relative to the current joint positions."""
    return tuple(range(NUM_ARM_JOINTS)) + (-1,)

  @property
  def control_hz(self) -> float:
    return self._control_hz

  @property
  def dt(self) -> float:
    """Control period in seconds."""
    return 1.0 / self._control_hz

  @property
  def n_substeps(self) -> int:
    """Physics steps per control step."""
    return self._n_substeps

  @property
  def instruction_length(self) -> int:
    return INSTRUCTION_LENGTH

  vocab_size: int = BASE_VOCAB_SIZE  # subclasses whose words come later raise it

  @property
  def vocab(self) -> tuple[str, ...]:
    """The prefix of :data:`VOCAB` that holds this env's words (ids as in :data:`VOCAB`)."""
    return VOCAB[: self.vocab_size]

  @property
  def mj_model(self) -> mujoco.MjModel:
    """The compiled C model (what the MJX model was built from)."""
    return self._mj_model

  @property
  def mjx_model(self):
    return self._mjx_model

  def host_step(self):
    """Under ``physics="mujoco"``, the batched step for Python loops with no host callback
    inside a compiled program (:meth:`envs.host_physics.HostPhysics.split_step`); None under
    MJX (``jit(vmap(step))`` is that already)."""
    return None if self._host is None else self._host.split_step(self.step)

  @property
  def max_joint_speed(self) -> float:
    """Rate limit (rad/s) of the arm's joint setpoints; 0 = none (see :meth:`_physics`)."""
    return self._max_joint_speed

  # -- shared helpers
  def _limited_setpoint(self, setpoint: jax.Array, target: jax.Array) -> jax.Array:
    """The actuator controls ``[nu]`` one physics step after ``setpoint`` on the way to
    ``target``: the arm's joints move by at most ``max_joint_speed * timestep``, the fingers
    jump (:meth:`_physics`)."""
    arm = jnp.asarray(self._idx.arm_ctrl)
    max_step = self._max_joint_speed * float(self._mj_model.opt.timestep)
    limited = setpoint[arm] + jnp.clip(target[arm] - setpoint[arm], -max_step, max_step)
    return target.at[arm].set(limited)

  def _physics(self, d, target: jax.Array, fields: dict | None = None):
    """``n_substeps`` physics steps toward the actuator targets ``[nu]``.

    The arm's joint setpoints move toward their targets by at most ``max_joint_speed *
    timestep`` per physics step (a velocity-limited position controller, as a real arm's
    trajectory interpolator; the fingers take their targets at once). ``d.ctrl`` holds the
    current setpoints between control steps. Without the limit a target across the joint
    range (a random or badly trained action) swung the links at up to 51 rad/s, which flung
    the block and spun it up until MJX's integration of the free body diverged
    (docs/envs.md, "Stability under any action").

    ``fields``: per-episode values of model fields (domain randomisation; the keys are
    :data:`envs.host_physics.MODEL_FIELDS`). Under ``physics="mujoco"`` the substeps run in
    C MuJoCo (:mod:`envs.host_physics`) on the setpoints computed here, and the positions
    come back through ``mjx.kinematics``.
    """
    if self._host is not None:
      return self._host_physics(d, target, fields)
    mx = self._mjx_model.replace(**fields) if fields else self._mjx_model
    if self._max_joint_speed <= 0:
      d = d.replace(ctrl=target)
      return jax.lax.fori_loop(0, self._n_substeps, lambda _, x: mjx.step(mx, x), d)

    def substep(_, x):
      return mjx.step(mx, x.replace(ctrl=self._limited_setpoint(x.ctrl, target)))

    return jax.lax.fori_loop(0, self._n_substeps, substep, d)

  def _host_physics(self, d, target: jax.Array, fields: dict | None):
    """:meth:`_physics` in C MuJoCo: the setpoints of every substep ``[n_substeps, nu]``
    from the same limiter, one host call, then kinematics at the positions before the last
    substep (what ``mjx.step`` leaves in ``xpos``, ``site_xpos``, ...)."""
    if self._max_joint_speed <= 0:
      controls = jnp.broadcast_to(target, (self._n_substeps,) + target.shape)
    else:

      def substep(setpoint, _):
        setpoint = self._limited_setpoint(setpoint, target)
        return setpoint, setpoint

      _, controls = jax.lax.scan(substep, d.ctrl, None, length=self._n_substeps)
    qpos, qvel, act, time, qpos_before = self._host.advance(d, controls, fields)
    d = mjx.kinematics(self._mjx_model, d.replace(qpos=qpos_before, ctrl=controls[-1]))
    return d.replace(
      qpos=qpos, qvel=qvel, act=act, time=time, qacc_warmstart=jnp.zeros_like(d.qacc_warmstart)
    )

  def _guarded_step(
    self, d, action: jax.Array, key_noise: jax.Array, action_noise: float, fields=None
  ):
    """One control step with the non-finite policy (``fields``: see :meth:`_physics`).

    A non-finite action is replaced by the previous controls (the arm holds its last
    target). If the physics itself produces a non-finite qpos/qvel, the pre-step state is
    kept. Either case returns ``ok = False`` so that the caller marks the episode failed.

    Returns:
      (new mjx.Data, applied action [7] (clipped, noised), ok: bool[])
    """
    finite = jnp.all(jnp.isfinite(action))
    a = jnp.clip(jnp.where(finite, action, 0.0), -1.0, 1.0)
    if action_noise > 0:
      a = jnp.clip(a + action_noise * jax.random.normal(key_noise, a.shape), -1.0, 1.0)
    ctrl = jnp.where(finite, action_to_ctrl(self._idx, self._mj_model.nu, a), d.ctrl)
    d_new = self._physics(d, ctrl, fields)
    physics_ok = jnp.all(jnp.isfinite(d_new.qpos)) & jnp.all(jnp.isfinite(d_new.qvel))
    d_new = jax.tree.map(lambda n, o: jnp.where(physics_ok, n, o), d_new, d)
    return d_new, a, finite & physics_ok

  def _arm_obs(self, d) -> jax.Array:
    """[6 + 6 + 1 + 3 + 6] = [22]: normalised q, qdot, gripper opening in [0, 1],
    tcp position, first two columns of the tcp rotation."""
    idx = self._idx
    q = d.qpos[idx.arm_qpos]
    qd = d.qvel[idx.arm_dof]
    opening = jnp.sum(d.qpos[idx.finger_qpos])[None] / (2 * FINGER_OPEN)
    r = d.site_xmat[idx.tcp_site]
    return jnp.concatenate(
      [normalise_q(idx, q), 0.1 * qd, opening, d.site_xpos[idx.tcp_site], r[:, 0], r[:, 1]]
    )

  def _q_to_action(self, q: jax.Array, gripper: jax.Array) -> jax.Array:
    return jnp.concatenate([normalise_q(self._idx, q), jnp.reshape(gripper, (1,))])


def step_done(
  step: jax.Array, horizon: int, success: jax.Array, failed: jax.Array, terminate_on_success: bool
) -> jax.Array:
  """1.0 at the horizon, after a non-finite failure, and (optionally) after success."""
  done = (step >= horizon) | (failed > 0)
  if terminate_on_success:
    done = done | (success > 0)
  return done.astype(jnp.float32)


def tree_where(cond, a: Any, b: Any):
  return jax.tree.map(lambda x, y: jnp.where(cond, x, y), a, b)
