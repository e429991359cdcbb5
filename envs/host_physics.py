"""C MuJoCo physics behind the envs' JAX interface (``physics="mujoco"``).

An arm env advances its physics by ``n_substeps`` MuJoCo steps per control step. Under
``physics="mjx"`` those are ``mjx.step`` calls inside the jitted program; under
``physics="mujoco"`` the same advance leaves the program through one ``jax.pure_callback`` per
control step (batched: ``vmap_method="broadcast_all"``, so a vmapped env makes one call for the
whole batch) into :func:`mujoco.rollout.Rollout.rollout`, whose persistent thread pool spreads
the batch over the machine's cores. Everything else (resets, observations, rewards, the
expert's IK, the joint-speed limiter's setpoints) stays in JAX, so an env stays jittable and
vmappable and ``cfjax.rollout`` stays one jitted function.

What crosses the callback, per environment (shapes for one env; a batch adds leading axes):

* in: ``qpos [nq]``, ``qvel [nv]``, ``act [na]``, ``time []`` (MuJoCo's full physics state,
  ``mjSTATE_FULLPHYSICS``), ``qacc_warmstart [nv]``, ``controls [n_substeps, nu]`` (the
  setpoints of every substep, computed in JAX), ``mocap_pos [nmocap, 3]`` and
  ``mocap_quat [nmocap, 4]`` (held for the control step), and the per-environment model
  fields of :data:`MODEL_FIELDS` that domain randomisation changes (the base model's
  values when it is off);
* out: the state after the control step (``qpos, qvel, act, time``) and ``qpos`` before its
  last substep, at which the caller evaluates ``mjx.kinematics``: after ``mj_step`` (and
  ``mjx.step``) MuJoCo's positions (``xpos``, ``site_xpos``, ...) are those computed at the
  start of the last step, so both backends hand the observation the same quantities.

The warm start: ``mujoco.rollout`` takes an initial ``qacc_warmstart`` but returns none, so
the solver's warm start carries across the substeps of a control step but not across control
steps; the next step starts from the ``qacc_warmstart`` the state holds, which this backend
sets to 0. A step is therefore a deterministic function of the travelling state, and a
checkpointed env resumes exactly. MuJoCo's automatic reset on numerical trouble is disabled
(``mjDSBL_AUTORESET``): a diverging state comes back non-finite, and the env's guard turns it
into ``ok = False`` as under MJX.
"""

from __future__ import annotations

import math
import sys
import threading
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import mujoco
from mujoco import rollout as mj_rollout
import numpy as np

from cfjax import _platform

PHYSICS = ("auto", "mjx", "mujoco")
# Model fields an env may vary per environment (domain randomisation) under this backend.
MODEL_FIELDS = ("geom_size", "geom_rbound", "pair_friction")
_CONTROL_SPEC = (
  mujoco.mjtState.mjSTATE_CTRL
  | mujoco.mjtState.mjSTATE_MOCAP_POS
  | mujoco.mjtState.mjSTATE_MOCAP_QUAT
)
_STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS


def check_physics(physics: str) -> None:
  """Refuses a physics backend not in :data:`PHYSICS`, naming it."""
  if physics not in PHYSICS:
    raise ValueError(f"physics must be one of {', '.join(PHYSICS)}, got {physics!r}")


def resolve(physics: str, platform: str | None = None) -> str:
  """The backend ``physics`` names: ``auto`` is ``mujoco`` on a CPU backend (``platform``,
  default ``jax.default_backend()``) and ``mjx`` on GPU or TPU."""
  check_physics(physics)
  if physics != "auto":
    return physics
  platform = platform or jax.default_backend()
  return "mujoco" if platform == "cpu" else "mjx"


_WARNED: set[str] = set()


def warn_if_off_cpu(platform: str | None = None) -> bool:
  """Prints one line (once per process and platform) when C MuJoCo physics is asked for on a
  GPU/TPU backend: it works, but every control step copies the batch to the host and back.
  Returns whether it warned."""
  platform = platform or jax.default_backend()
  if platform == "cpu" or platform in _WARNED:
    return False
  _WARNED.add(platform)
  print(
    f"warning: physics=mujoco on the {platform} backend steps C MuJoCo on the host's "
    f"{thread_count()} cores, copying every control step's batch off the device and back "
    "(slow); physics=mjx (or auto) steps on the device",
    file=sys.stderr,
    flush=True,
  )
  return True


def thread_count() -> int:
  """The cores this process may run on (the rollout pool's size)."""
  return _platform.usable_cores()


_POOL: mj_rollout.Rollout | None = None
_POOL_LOCK = threading.Lock()


def _pool() -> mj_rollout.Rollout:
  """The process's persistent rollout thread pool (made on first use, one per process)."""
  global _POOL
  if _POOL is None:
    _POOL = mj_rollout.Rollout(nthread=thread_count())
  return _POOL


class HostPhysics:
  """The C physics of one compiled model: ``advance`` is a JAX function (jit/vmap-safe).

  Args:
    mj_model: the env's compiled model (its solver options already set); copied, so the
      env's model is never touched. Automatic reset is disabled on the copy.
    n_substeps: MuJoCo steps per control step.
  """

  def __init__(self, mj_model: mujoco.MjModel, n_substeps: int):
    model = _copy_model(mj_model)
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
    self._model = model
    self._n = int(n_substeps)
    self._nq, self._nv, self._na = model.nq, model.nv, model.na
    self._nu, self._nmocap = model.nu, model.nmocap
    self._nstate = mujoco.mj_stateSize(model, _STATE_SPEC)
    if self._nstate != 1 + self._nq + self._nv + self._na:
      raise ValueError(
        "physics='mujoco' supports models whose full physics state is (time, qpos, qvel, act); "
        f"this one has {self._nstate} entries (history or plugin state)"
      )
    self._datas: list[mujoco.MjData] = []
    self._copies: list[mujoco.MjModel] = []  # per-environment models (randomised fields)
    self._mode = threading.local()  # what advance does while a split step is traced

  @property
  def model(self) -> mujoco.MjModel:
    """The model the rollouts step (the env's, with automatic reset disabled)."""
    return self._model

  # -- JAX side
  def advance(self, d, controls: jax.Array, fields: dict[str, jax.Array] | None = None):
    """``mjx.Data`` after ``n_substeps`` C MuJoCo steps under ``controls [n_substeps, nu]``.

    ``fields``: per-environment values of some of :data:`MODEL_FIELDS` (domain
    randomisation); the others are the model's. Returns ``(qpos, qvel, act, time,
    qpos_before_last)`` as float32 arrays shaped like ``d``'s.
    """
    fields = dict(fields or {})
    unknown = sorted(set(fields) - set(MODEL_FIELDS))
    if unknown:
      raise ValueError(f"physics='mujoco' cannot vary {unknown}; it varies {MODEL_FIELDS}")
    names = tuple(sorted(fields))
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    args = (
      f32(d.qpos),
      f32(d.qvel),
      f32(d.act),
      f32(d.time),
      f32(d.qacc_warmstart),
      f32(controls),
      f32(d.mocap_pos),
      f32(d.mocap_quat),
    ) + tuple(f32(fields[k]) for k in names)
    out = (
      jax.ShapeDtypeStruct((self._nq,), jnp.float32),
      jax.ShapeDtypeStruct((self._nv,), jnp.float32),
      jax.ShapeDtypeStruct((self._na,), jnp.float32),
      jax.ShapeDtypeStruct((), jnp.float32),
      jax.ShapeDtypeStruct((self._nq,), jnp.float32),
    )
    mode = getattr(self._mode, "value", None)
    if isinstance(mode, _Capture):
      raise _Captured(names, args)
    if mode is not None:  # _Inject: the host's results of this very call
      return tuple(mode.outputs)
    return jax.pure_callback(
      lambda *a: self._host_advance(names, *a), out, *args, vmap_method="broadcast_all"
    )

  def split_step(self, step: Callable) -> Callable:
    """``step(state, action)`` (an env's unbatched step) as a Python function of a batch
    that runs no host callback inside a compiled program: ``jit(vmap)`` of the step up to
    the physics (its inputs), the C physics on the host, then ``jit(vmap)`` of the step with
    those results. Same values as ``jit(vmap(step))``; both programs are kept by JAX's
    persistent compilation cache, which skips programs with host callbacks. For states on
    one device (the host loop of ``cfjax.rollouts``); sharded states take the callback."""
    names_of: dict = {}

    def inputs(state, action):
      with self._mode_set(_Capture()):
        try:
          step(state, action)
        except _Captured as captured:
          names_of["names"] = captured.names
          return captured.args
      raise RuntimeError("the env step never advanced its physics")

    def finish(state, action, outputs):
      with self._mode_set(_Inject(outputs)):
        return step(state, action)

    inputs_jit = jax.jit(jax.vmap(inputs))
    finish_jit = jax.jit(jax.vmap(finish))
    callback_jit = jax.jit(jax.vmap(step))

    def batched(state, action):
      if len(state.obs.sharding.device_set) > 1:
        return callback_jit(state, action)
      args = inputs_jit(state, action)
      outputs = self._host_advance(names_of["names"], *(np.asarray(a) for a in args))
      device = next(iter(state.obs.sharding.device_set))
      committed = getattr(state.obs, "committed", False)
      outputs = tuple(jax.device_put(o, device) if committed else jnp.asarray(o) for o in outputs)
      return finish_jit(state, action, outputs)

    batched.halves = (inputs_jit, finish_jit)  # for tests: neither holds a host callback
    return batched

  def _mode_set(self, value):
    return _ModeSet(self._mode, value)

  # -- host side
  def _host_advance(
    self, names: Sequence[str], qpos, qvel, act, time, warm, controls, mpos, mquat, *fields
  ):
    lead = qpos.shape[:-1]
    b = int(math.prod(lead))
    flat = lambda x, *tail: np.asarray(x, np.float64).reshape((b,) + tail)
    state0 = np.concatenate(
      [flat(time, 1), flat(qpos, self._nq), flat(qvel, self._nv), flat(act, self._na)], axis=1
    )
    ctrl = flat(controls, self._n, self._nu)
    mocap = np.concatenate([flat(mpos, self._nmocap * 3), flat(mquat, self._nmocap * 4)], axis=1)
    control = np.concatenate(
      [ctrl, np.broadcast_to(mocap[:, None, :], (b, self._n, mocap.shape[1]))], axis=2
    )
    control = np.ascontiguousarray(control)
    warm = np.ascontiguousarray(flat(warm, self._nv))
    with _POOL_LOCK:  # one batch at a time in the pool (several devices call concurrently)
      models = self._models(names, [flat(f, *np.shape(f)[len(lead) :]) for f in fields], b)
      datas = self._thread_datas()
      state = np.empty((b, self._n, self._nstate))
      _pool().rollout(
        models,
        datas,
        state0,
        control,
        control_spec=int(_CONTROL_SPEC),
        initial_warmstart=warm,
        state=state,
      )
    nq, nv = self._nq, self._nv
    last = state[:, -1]
    before = state[:, -2, 1 : 1 + nq] if self._n > 1 else state0[:, 1 : 1 + nq]
    shape = lambda x, *tail: np.asarray(x, np.float32).reshape(lead + tail)
    return (
      shape(last[:, 1 : 1 + nq], nq),
      shape(last[:, 1 + nq : 1 + nq + nv], nv),
      shape(last[:, 1 + nq + nv :], self._na),
      shape(last[:, 0]),
      shape(before, nq),
    )

  def _thread_datas(self) -> list[mujoco.MjData]:
    if len(self._datas) != thread_count():
      self._datas = [mujoco.MjData(self._model) for _ in range(thread_count())]
    return self._datas

  def _models(self, names, fields, b: int):
    """The model, or ``b`` per-environment copies with ``fields`` written into them."""
    if not names:
      return self._model
    while len(self._copies) < b:
      self._copies.append(_copy_model(self._model))
    for name, values in zip(names, fields):
      for i in range(b):
        getattr(self._copies[i], name)[...] = values[i]
    return self._copies[:b]


class _Capture:
  """advance raises :class:`_Captured` with its inputs (tracing a split step's first half)."""


class _Inject:
  """advance returns ``outputs`` (tracing a split step's second half)."""

  def __init__(self, outputs):
    self.outputs = outputs


class _Captured(Exception):
  def __init__(self, names, args):
    super().__init__("physics inputs")
    self.names, self.args = names, args


class _ModeSet:
  """Sets a thread-local mode for the duration of a ``with`` block."""

  def __init__(self, local: threading.local, value):
    self._local, self._value = local, value

  def __enter__(self):
    self._previous = getattr(self._local, "value", None)
    self._local.value = self._value

  def __exit__(self, *exc):
    self._local.value = self._previous
    return False


def _copy_model(m: mujoco.MjModel) -> mujoco.MjModel:
  import copy  # pylint: disable=import-outside-toplevel

  return copy.deepcopy(m)
