"""Demonstrations in memory: a :class:`DemoSet` of padded arrays (N episodes, T steps).

* ``obs [N, T, obs]``: the observation before each action (``obs[i, t]`` is what the expert saw
  when it chose ``actions[i, t]``);
* ``actions [N, T, A]``: the executed actions;
* ``instruction [N, T, W] int32``: the instruction tokens in force at each step (constant
  over an episode for single-task envs; a chained env such as arm_chain switches them as
  its subtasks succeed), zero for steps ``t >= length[i]``;
* ``length [N] int32``: valid steps per episode; steps ``t >= length[i]`` are zero padding;
* ``success [N] bool``;
* ``final_obs [N, obs]`` (optional): the observation after the last valid action;
* metadata (static, not pytree leaves): ``env_name``, ``control_hz``, ``format_version`` and a
  JSON string of free-form attributes (``attrs`` parses it: generating seed, kept fraction, ...).
  ``obs_size``, ``action_size``, ``instruction_length`` and ``max_steps`` are read off the arrays.

:func:`make_demo_set` builds and :func:`check_demos` validates one; the on-disk form is
:mod:`cfjax.data.hdf5`.
"""

from __future__ import annotations

import json
from typing import Any, Mapping, Optional

from cfjax import _platform  # noqa: F401  (sets XLA_FLAGS before jax is imported)

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

__all__ = ["FORMAT_VERSION", "DemoSet", "make_demo_set", "check_demos", "select_episodes"]

# Version of the in-memory and on-disk format (cfjax.data.hdf5 writes and checks it).
FORMAT_VERSION = 2  # 2: per-step instructions [N, T, W] (1: one per episode, [N, W])
READABLE_VERSIONS = (1, 2)  # on disk; a version-1 file's instruction is repeated over its steps


@struct.dataclass
class DemoSet:
  """Padded demonstrations; arrays may be numpy or jax (a pytree of its array fields).

  Attributes:
    obs: ``[N, T, obs]`` observation before each action, zero for ``t >= length``.
    actions: ``[N, T, A]`` executed actions, zero for ``t >= length``.
    instruction: ``[N, T, W] int32`` instruction tokens in force at each step.
    length: ``[N] int32`` valid steps per episode, ``0 <= length <= T``.
    success: ``[N] bool`` whether the episode succeeded.
    final_obs: ``[N, obs]`` observation after the last valid action, or None.
    env_name: name of the generating env (static).
    control_hz: control frequency of the env in Hz (static; 0.0 when unknown).
    attrs_json: free-form attributes as a JSON object string (static; see ``attrs``).
    format_version: in-memory/on-disk format version (static).
  """

  obs: Any
  actions: Any
  instruction: Any
  length: Any
  success: Any
  final_obs: Any = None
  env_name: str = struct.field(pytree_node=False, default="")
  control_hz: float = struct.field(pytree_node=False, default=0.0)
  attrs_json: str = struct.field(pytree_node=False, default="{}")
  format_version: int = struct.field(pytree_node=False, default=FORMAT_VERSION)

  @property
  def num_episodes(self) -> int:
    return int(self.obs.shape[0])

  @property
  def max_steps(self) -> int:
    return int(self.obs.shape[1])

  @property
  def obs_size(self) -> int:
    return int(self.obs.shape[2])

  @property
  def action_size(self) -> int:
    return int(self.actions.shape[2])

  @property
  def instruction_length(self) -> int:
    return int(self.instruction.shape[-1])

  @property
  def attrs(self) -> dict:
    """Free-form attributes (a fresh dict parsed from ``attrs_json``)."""
    return json.loads(self.attrs_json)

  def as_numpy(self) -> "DemoSet":
    """The same set with numpy array fields (host copies)."""
    return jax.tree.map(np.asarray, self)

  def as_jax(self) -> "DemoSet":
    """The same set with jax array fields (on the default device)."""
    return jax.tree.map(jnp.asarray, self)


def _attrs_to_json(attrs: Optional[Mapping[str, Any]]) -> str:
  if attrs is None:
    return "{}"
  if not isinstance(attrs, Mapping):
    raise ValueError(f"attrs must be a mapping of str to JSON-serialisable values, got {attrs!r}")
  try:
    return json.dumps(dict(attrs), sort_keys=True)
  except TypeError as e:
    raise ValueError(f"attrs must be JSON-serialisable, got {attrs!r}: {e}") from None


def make_demo_set(
  obs,
  actions,
  instruction,
  length,
  success,
  *,
  final_obs=None,
  env_name: str = "",
  control_hz: float = 0.0,
  attrs: Optional[Mapping[str, Any]] = None,
) -> DemoSet:
  """Builds and validates a :class:`DemoSet` of numpy arrays.

  Args:
    obs: ``[N, T, obs]`` float, zero for steps ``>= length``.
    actions: ``[N, T, A]`` float, zero for steps ``>= length``.
    instruction: ``[N, T, W]`` integer, or ``[N, W]`` (one instruction per episode,
      repeated over the T steps).
    length: ``[N]`` integer in ``[0, T]``.
    success: ``[N]`` bool (or 0/1).
    final_obs: ``[N, obs]`` float or None.
    env_name: generating env's name.
    control_hz: env control frequency (Hz).
    attrs: free-form JSON-serialisable attributes.

  Returns:
    The validated DemoSet (instruction and length as int32, success as bool).
  """
  success = np.asarray(success)
  if success.dtype != np.bool_:
    if not np.all((success == 0) | (success == 1)):
      raise ValueError(f"success must be bool or 0/1, got values {np.unique(success)}")
    success = success.astype(bool)
  instruction = np.asarray(instruction)
  length = np.asarray(length)
  for name, arr in (("instruction", instruction), ("length", length)):
    if not np.issubdtype(arr.dtype, np.integer):
      raise ValueError(f"{name} must have an integer dtype, got {arr.dtype}")
  obs = np.asarray(obs)
  if instruction.ndim == 2 and obs.ndim == 3 and length.ndim == 1:
    # One instruction per episode: in force at each valid step, zero padding after.
    valid = np.arange(obs.shape[1])[None, :] < length[:, None]
    instruction = instruction[:, None, :] * valid[..., None]
  demos = DemoSet(
    obs=obs,
    actions=np.asarray(actions),
    instruction=instruction.astype(np.int32),
    length=length.astype(np.int32),
    success=success,
    final_obs=None if final_obs is None else np.asarray(final_obs),
    env_name=str(env_name),
    control_hz=float(control_hz),
    attrs_json=_attrs_to_json(attrs),
  )
  check_demos(demos)
  return demos


def check_demos(demos: DemoSet) -> None:
  """Validates a DemoSet's shapes, dtypes, lengths, zero padding and finiteness (on host).

  Raises:
    ValueError: naming the bad field, its value, and what is allowed.
  """
  if not isinstance(demos, DemoSet):
    raise ValueError(f"expected a DemoSet, got {type(demos).__name__}")
  if demos.format_version != FORMAT_VERSION:
    raise ValueError(
      f"DemoSet.format_version={demos.format_version!r}; this cfjax holds {FORMAT_VERSION}"
    )
  obs, actions = np.asarray(demos.obs), np.asarray(demos.actions)
  instruction, length = np.asarray(demos.instruction), np.asarray(demos.length)
  success = np.asarray(demos.success)
  for name, arr, rank in (
    ("obs", obs, 3),
    ("actions", actions, 3),
    ("instruction", instruction, 3),
    ("length", length, 1),
    ("success", success, 1),
  ):
    if arr.ndim != rank:
      raise ValueError(f"DemoSet.{name} must have rank {rank}, got shape {arr.shape}")
  n, t = obs.shape[:2]
  if actions.shape[:2] != (n, t):
    raise ValueError(
      f"DemoSet.actions shape {actions.shape} disagrees with obs shape {obs.shape}: "
      f"expected [N={n}, T={t}, A]"
    )
  if instruction.shape[:2] != (n, t):
    raise ValueError(
      f"DemoSet.instruction shape {instruction.shape} disagrees with obs shape {obs.shape}: "
      f"expected [N={n}, T={t}, W]"
    )
  for name, arr in (("length", length), ("success", success)):
    if arr.shape[0] != n:
      raise ValueError(f"DemoSet.{name} has {arr.shape[0]} episodes, expected N={n} as in obs")
  for name, arr in (("obs", obs), ("actions", actions)):
    if not np.issubdtype(arr.dtype, np.floating):
      raise ValueError(f"DemoSet.{name} must be floating point, got dtype {arr.dtype}")
  if not np.issubdtype(instruction.dtype, np.integer):
    raise ValueError(f"DemoSet.instruction must be integer, got dtype {instruction.dtype}")
  if not np.issubdtype(length.dtype, np.integer):
    raise ValueError(f"DemoSet.length must be integer, got dtype {length.dtype}")
  if success.dtype != np.bool_:
    raise ValueError(f"DemoSet.success must be bool, got dtype {success.dtype}")
  bad = np.flatnonzero((length < 0) | (length > t))
  if bad.size:
    raise ValueError(f"DemoSet.length[{bad[0]}]={length[bad[0]]} is outside [0, T={t}]")
  pad = np.arange(t)[None, :] >= length[:, None]  # [N, T]
  nonzero = np.argwhere(pad & np.any(instruction != 0, axis=-1))
  if nonzero.size:
    i, s = nonzero[0]
    raise ValueError(
      f"DemoSet.instruction[{i}, {s}] is padding (length[{i}]={length[i]}) but not zero: "
      f"{instruction[i, s]}"
    )
  for name, arr in (("obs", obs), ("actions", actions)):
    if not np.all(np.isfinite(arr)):
      i, s = np.argwhere(~np.all(np.isfinite(arr), axis=-1))[0]
      raise ValueError(f"DemoSet.{name}[{i}, {s}] is not finite: {arr[i, s]}")
    nonzero = np.argwhere(pad & np.any(arr != 0, axis=-1))
    if nonzero.size:
      i, s = nonzero[0]
      raise ValueError(
        f"DemoSet.{name}[{i}, {s}] is padding (length[{i}]={length[i]}) but not zero: {arr[i, s]}"
      )
  if demos.final_obs is not None:
    final_obs = np.asarray(demos.final_obs)
    if final_obs.shape != (n, obs.shape[2]):
      raise ValueError(
        f"DemoSet.final_obs has shape {final_obs.shape}, expected [N={n}, obs={obs.shape[2]}]"
      )
    if not np.all(np.isfinite(final_obs)):
      i = np.flatnonzero(~np.all(np.isfinite(final_obs), axis=-1))[0]
      raise ValueError(f"DemoSet.final_obs[{i}] is not finite: {final_obs[i]}")
  try:
    attrs = json.loads(demos.attrs_json)
  except (TypeError, json.JSONDecodeError) as e:
    raise ValueError(f"DemoSet.attrs_json is not JSON: {demos.attrs_json!r} ({e})") from None
  if not isinstance(attrs, dict):
    raise ValueError(f"DemoSet.attrs_json must encode a JSON object, got {demos.attrs_json!r}")


def select_episodes(demos: DemoSet, indices) -> DemoSet:
  """Episodes ``indices`` (an int array or a bool mask of length N) of ``demos``, as numpy."""
  demos = demos.as_numpy()
  indices = np.asarray(indices)
  if indices.dtype == np.bool_ and indices.shape != (demos.num_episodes,):
    raise ValueError(
      f"a bool episode mask must have shape ({demos.num_episodes},), got {indices.shape}"
    )
  if indices.dtype != np.bool_ and not np.issubdtype(indices.dtype, np.integer):
    raise ValueError(f"indices must be integers or a bool mask, got dtype {indices.dtype}")
  return jax.tree.map(lambda x: x[indices], demos)
