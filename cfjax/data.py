"""Demonstrations: in-memory padded arrays, an HDF5 file format, batched generation, pair sampling.

In memory a demonstration set is a :class:`DemoSet` of padded arrays (N episodes, T steps):

* ``obs [N, T, obs]``: the observation before each action (``obs[i, t]`` is what the expert saw
  when it chose ``actions[i, t]``);
* ``actions [N, T, A]``: the executed actions;
* ``instruction [N, W] int32``: the instruction tokens of each episode;
* ``length [N] int32``: valid steps per episode; steps ``t >= length[i]`` are zero padding;
* ``success [N] bool``;
* ``final_obs [N, obs]`` (optional): the observation after the last valid action;
* metadata (static, not pytree leaves): ``env_name``, ``control_hz``, ``format_version`` and a
  JSON string of free-form attributes (``attrs`` parses it: generating seed, kept fraction, ...).
  ``obs_size``, ``action_size``, ``instruction_length`` and ``max_steps`` are read off the arrays.

On disk (HDF5 through h5py) the layout follows robomimic's, one group per episode holding only
its valid steps::

  /data                                  group
    attrs  cfjax_format_version = 1      int; a file without it, or with another value, is refused
           env_name                      str
           env_args                      JSON str {"env_name", "type": "cfjax",
                                                   "env_kwargs": {"control_hz"}}
           total                         int, sum of num_samples over the episodes (robomimic)
           num_demos                     int, number of demo_<i> groups
           obs_size, action_size,        int, shapes shared by every episode
           instruction_length, max_steps
           control_hz                    float
           cfjax_attrs                   JSON str, free-form attributes
    /data/demo_<i>                       group, i = 0 .. N-1 (sorted by the integer i)
      attrs  num_samples                 int, valid steps (the episode's ``length``)
             success                     bool
      obs          [num_samples, obs_size]     float
      actions      [num_samples, action_size]  float
      instruction  [instruction_length]        int
      final_obs    [obs_size]                  float (optional; all episodes or none)

It differs from robomimic in that ``obs`` is one dataset rather than a group of modality keys,
and ``rewards``/``dones``/``states``/``next_obs`` are not stored. :func:`save_demos` writes
atomically; :func:`load_demos` validates everything above and raises :class:`DemoFormatError`
(a ``ValueError``) naming the file, the bad value and what was expected.

:func:`generate_demos` rolls out an env's scripted expert, batched by ``vmap`` inside one jitted
``lax.scan`` over ``env.horizon`` control steps. :func:`sample_chunk_pairs` cuts pairs of
consecutive chunk windows (starts ``t - S`` and ``t``) for the supervised objective (DESIGN.md
§2).
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import math
import os
import re
import tempfile
from typing import Any, Mapping, Optional

from cfjax import _platform  # noqa: F401  (sets XLA_FLAGS before jax is imported)

import chex
import h5py
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from cfjax.chunking import ChunkSpec

FORMAT_VERSION = 1
_DEMO_RE = re.compile(r"^demo_(\d+)$")
_KEEP_CHOICES = ("success", "all")

logger = logging.getLogger(__name__)


class DemoFormatError(ValueError):
  """A demonstration file is unreadable, malformed, or not what the caller expected."""


class DemoFileNotFoundError(FileNotFoundError, ValueError):
  """The demonstration file does not exist (caught by both ``FileNotFoundError`` and
  ``ValueError`` handlers)."""


# --------------------------------------------------------------------------------------------
# In-memory form.


@struct.dataclass
class DemoSet:
  """Padded demonstrations; arrays may be numpy or jax (a pytree of its array fields).

  Attributes:
    obs: ``[N, T, obs]`` observation before each action, zero for ``t >= length``.
    actions: ``[N, T, A]`` executed actions, zero for ``t >= length``.
    instruction: ``[N, W] int32`` instruction tokens.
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
    return int(self.instruction.shape[1])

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


def make_demo_set(obs, actions, instruction, length, success, *, final_obs=None,
                  env_name: str = "", control_hz: float = 0.0,
                  attrs: Optional[Mapping[str, Any]] = None) -> DemoSet:
  """Builds and validates a :class:`DemoSet` of numpy arrays.

  Args:
    obs: ``[N, T, obs]`` float, zero for steps ``>= length``.
    actions: ``[N, T, A]`` float, zero for steps ``>= length``.
    instruction: ``[N, W]`` integer.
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
  demos = DemoSet(
      obs=np.asarray(obs), actions=np.asarray(actions),
      instruction=instruction.astype(np.int32), length=length.astype(np.int32),
      success=success, final_obs=None if final_obs is None else np.asarray(final_obs),
      env_name=str(env_name), control_hz=float(control_hz), attrs_json=_attrs_to_json(attrs))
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
        f"DemoSet.format_version={demos.format_version!r}; this cfjax reads {FORMAT_VERSION}")
  obs, actions = np.asarray(demos.obs), np.asarray(demos.actions)
  instruction, length = np.asarray(demos.instruction), np.asarray(demos.length)
  success = np.asarray(demos.success)
  for name, arr, rank in (("obs", obs, 3), ("actions", actions, 3), ("instruction", instruction, 2),
                          ("length", length, 1), ("success", success, 1)):
    if arr.ndim != rank:
      raise ValueError(f"DemoSet.{name} must have rank {rank}, got shape {arr.shape}")
  n, t = obs.shape[:2]
  if actions.shape[:2] != (n, t):
    raise ValueError(
        f"DemoSet.actions shape {actions.shape} disagrees with obs shape {obs.shape}: "
        f"expected [N={n}, T={t}, A]")
  for name, arr in (("instruction", instruction), ("length", length), ("success", success)):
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
    raise ValueError(
        f"DemoSet.length[{bad[0]}]={length[bad[0]]} is outside [0, T={t}]")
  pad = np.arange(t)[None, :] >= length[:, None]  # [N, T]
  for name, arr in (("obs", obs), ("actions", actions)):
    if not np.all(np.isfinite(arr)):
      i, s = np.argwhere(~np.all(np.isfinite(arr), axis=-1))[0]
      raise ValueError(f"DemoSet.{name}[{i}, {s}] is not finite: {arr[i, s]}")
    nonzero = np.argwhere(pad & np.any(arr != 0, axis=-1))
    if nonzero.size:
      i, s = nonzero[0]
      raise ValueError(
          f"DemoSet.{name}[{i}, {s}] is padding (length[{i}]={length[i]}) but not zero: "
          f"{arr[i, s]}")
  if demos.final_obs is not None:
    final_obs = np.asarray(demos.final_obs)
    if final_obs.shape != (n, obs.shape[2]):
      raise ValueError(
          f"DemoSet.final_obs has shape {final_obs.shape}, expected [N={n}, obs={obs.shape[2]}]")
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
        f"a bool episode mask must have shape ({demos.num_episodes},), got {indices.shape}")
  if indices.dtype != np.bool_ and not np.issubdtype(indices.dtype, np.integer):
    raise ValueError(f"indices must be integers or a bool mask, got dtype {indices.dtype}")
  return jax.tree.map(lambda x: x[indices], demos)


# --------------------------------------------------------------------------------------------
# On disk.


def _json_default(value):
  if isinstance(value, np.generic):
    return value.item()
  if isinstance(value, np.ndarray):
    return value.tolist()
  raise TypeError(f"{type(value).__name__} is not JSON serialisable")


# Largest magnitude a stored observation or action may have (HDF5 has no checksum of its own:
# a file without the per-episode digest is at least bounded, so that a flipped exponent bit
# is named here rather than ending as a NaN loss).
MAX_ABS_VALUE = 1e4


def _episode_digest(arrays: dict) -> str:
  """SHA-256 over an episode's arrays (names, dtypes, shapes and bytes), in a fixed order."""
  digest = hashlib.sha256()
  for name in sorted(arrays):
    value = np.ascontiguousarray(arrays[name])
    digest.update(f"{name}:{value.dtype.str}:{value.shape};".encode())
    digest.update(value.tobytes())
  return digest.hexdigest()


def save_demos(path, demos: DemoSet) -> None:
  """Writes ``demos`` to an HDF5 file at ``path`` (layout in the module docstring), atomically.

  The file is written to a temporary file in the same folder, fsynced, then moved over
  ``path`` with ``os.replace``; an existing file at ``path`` is untouched if anything fails.

  Args:
    path: destination file path; its folder must exist.
    demos: the demonstrations (validated with :func:`check_demos` first).
  """
  demos = demos.as_numpy()
  check_demos(demos)
  path = os.fspath(path)
  folder = os.path.dirname(os.path.abspath(path))
  fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=folder)
  os.close(fd)
  try:
    with h5py.File(tmp, "w") as f:
      data = f.create_group("data")
      data.attrs["cfjax_format_version"] = FORMAT_VERSION
      data.attrs["env_name"] = demos.env_name
      data.attrs["env_args"] = json.dumps({
          "env_name": demos.env_name, "type": "cfjax",
          "env_kwargs": {"control_hz": demos.control_hz}})
      data.attrs["total"] = int(np.sum(demos.length))
      data.attrs["num_demos"] = demos.num_episodes
      data.attrs["obs_size"] = demos.obs_size
      data.attrs["action_size"] = demos.action_size
      data.attrs["instruction_length"] = demos.instruction_length
      data.attrs["max_steps"] = demos.max_steps
      data.attrs["control_hz"] = float(demos.control_hz)
      data.attrs["cfjax_attrs"] = demos.attrs_json
      for i in range(demos.num_episodes):
        n = int(demos.length[i])
        g = data.create_group(f"demo_{i}")
        g.attrs["num_samples"] = n
        g.attrs["success"] = bool(demos.success[i])
        arrays = {"obs": demos.obs[i, :n], "actions": demos.actions[i, :n],
                  "instruction": demos.instruction[i]}
        if demos.final_obs is not None:
          arrays["final_obs"] = demos.final_obs[i]
        for name, value in arrays.items():
          g.create_dataset(name, data=value)
        g.attrs["sha256"] = _episode_digest(arrays)
    fd = os.open(tmp, os.O_RDONLY)
    try:
      os.fsync(fd)
    finally:
      os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the usual permissions
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.unlink(tmp)
    raise
  try:  # make the rename itself durable
    dir_fd = os.open(folder, os.O_RDONLY)
  except OSError:
    return
  try:
    os.fsync(dir_fd)
  except OSError:
    pass
  finally:
    os.close(dir_fd)


def _attr(path, obj, name, kind):
  """Reads attribute ``name`` of h5py object ``obj`` as Python type ``kind``."""
  if name not in obj.attrs:
    raise DemoFormatError(f"{path}: {obj.name} has no attribute {name!r}")
  value = obj.attrs[name]
  if kind is str:
    if isinstance(value, bytes):
      value = value.decode("utf-8")
    if not isinstance(value, str):
      raise DemoFormatError(
          f"{path}: attribute {obj.name}.{name}={value!r} must be a string")
    return value
  value = np.asarray(value)
  if value.shape != ():
    raise DemoFormatError(
        f"{path}: attribute {obj.name}.{name} must be a scalar, got shape {value.shape}")
  if kind is bool:
    if value.dtype == np.bool_ or (np.issubdtype(value.dtype, np.integer) and value in (0, 1)):
      return bool(value)
    raise DemoFormatError(f"{path}: attribute {obj.name}.{name}={value!r} must be a bool")
  if kind is int:
    if np.issubdtype(value.dtype, np.integer):
      return int(value)
    raise DemoFormatError(f"{path}: attribute {obj.name}.{name}={value!r} must be an integer")
  if kind is float:
    if np.issubdtype(value.dtype, np.number) and not np.issubdtype(value.dtype, np.bool_):
      return float(value)
    raise DemoFormatError(f"{path}: attribute {obj.name}.{name}={value!r} must be a number")
  raise TypeError(kind)


def _json_attr(path, obj, name):
  text = _attr(path, obj, name, str)
  try:
    value = json.loads(text)
  except json.JSONDecodeError as e:
    raise DemoFormatError(f"{path}: attribute {obj.name}.{name} is not JSON ({e}): {text!r}") \
        from None
  if not isinstance(value, dict):
    raise DemoFormatError(f"{path}: attribute {obj.name}.{name} must be a JSON object: {text!r}")
  return value


def _dataset(path, group, name, shape, kind):
  """Reads dataset ``name`` of ``group`` checking its shape and dtype kind ('f' or 'i')."""
  if name not in group:
    raise DemoFormatError(f"{path}: {group.name} has no dataset {name!r}")
  ds = group[name]
  if not isinstance(ds, h5py.Dataset):
    raise DemoFormatError(f"{path}: {ds.name} must be a dataset, got {type(ds).__name__}")
  if ds.shape != shape:
    raise DemoFormatError(
        f"{path}: {ds.name} has shape {ds.shape}, expected {shape} "
        "(num_samples and the obs_size/action_size/instruction_length of /data)")
  ok = (np.issubdtype(ds.dtype, np.floating) if kind == "f"
        else np.issubdtype(ds.dtype, np.integer))
  if not ok:
    want = "floating point" if kind == "f" else "integer"
    raise DemoFormatError(f"{path}: {ds.name} has dtype {ds.dtype}, expected {want}")
  value = ds[()]
  if kind == "f" and not np.all(np.isfinite(value)):
    bad = np.argwhere(~np.isfinite(value))
    first = tuple(int(i) for i in bad[0])
    raise DemoFormatError(
        f"{path}: {ds.name} has {len(bad)} non-finite value(s), first at index {first}: "
        f"{value[first]}; expected finite values")
  return value


def load_demos(path, *, env_name: Optional[str] = None, obs_size: Optional[int] = None,
               action_size: Optional[int] = None) -> DemoSet:
  """Reads and validates a demonstration file written by :func:`save_demos`.

  Args:
    path: the HDF5 file.
    env_name: if given, the file's env name must equal it.
    obs_size: if given, the file's observation size must equal it.
    action_size: if given, the file's action size must equal it.

  Returns:
    A DemoSet of numpy arrays, padded to the file's ``max_steps``.

  Raises:
    DemoFileNotFoundError: the file does not exist.
    DemoFormatError: the file is not HDF5, is truncated or corrupt, has a missing or other
      format version, missing datasets or attributes, shapes that disagree, non-finite values,
      or does not match the expected env name / sizes.
  """
  path = os.fspath(path)
  if not os.path.exists(path):
    raise DemoFileNotFoundError(2, "demonstration file does not exist", path)
  if os.path.isdir(path):
    raise DemoFormatError(f"{path}: is a folder, expected an HDF5 demonstration file")
  try:
    with h5py.File(path, "r") as f:
      return _read_demos(path, f, env_name=env_name, obs_size=obs_size, action_size=action_size)
  except DemoFormatError:
    raise
  except (OSError, KeyError, RuntimeError) as e:
    # h5py raises OSError for files that are not HDF5, truncated or corrupt, and KeyError /
    # RuntimeError for damaged objects inside an otherwise readable file.
    raise DemoFormatError(
        f"{path}: not a readable HDF5 demonstration file (truncated, corrupt or not HDF5): "
        f"{type(e).__name__}: {e}") from e


def _check_episode_values(path, g, obs, actions, instruction, final_obs) -> None:
  """The episode's digest (files written since it was added) and value bounds (all files)."""
  arrays = {"obs": obs, "actions": actions, "instruction": instruction}
  if final_obs is not None:
    arrays["final_obs"] = final_obs
  if "sha256" in g.attrs:
    stored = g.attrs["sha256"]
    stored = stored.decode() if isinstance(stored, bytes) else str(stored)
    if stored != _episode_digest(arrays):
      raise DemoFormatError(
          f"{path}: {g.name} does not match its sha256 digest: its data changed after it was "
          "written (a damaged or edited file); regenerate or restore it")
  for name in ("obs", "actions", "final_obs"):
    value = arrays.get(name)
    if value is not None and value.size and not np.max(np.abs(value)) <= MAX_ABS_VALUE:
      raise DemoFormatError(
          f"{path}: {g.name}/{name} holds {float(np.max(np.abs(value))):.3g}, beyond the "
          f"±{MAX_ABS_VALUE:g} any cfjax env observes or takes (a damaged file?)")


def _read_demos(path, f, *, env_name, obs_size, action_size) -> DemoSet:
  if "data" not in f or not isinstance(f["data"], h5py.Group):
    raise DemoFormatError(f"{path}: has no /data group; not a cfjax/robomimic demonstration file")
  data = f["data"]
  if "cfjax_format_version" not in data.attrs:
    raise DemoFormatError(
        f"{path}: /data has no 'cfjax_format_version' attribute; expected "
        f"cfjax_format_version={FORMAT_VERSION} (was this file written by cfjax.data.save_demos?)")
  version = _attr(path, data, "cfjax_format_version", int)
  if version != FORMAT_VERSION:
    raise DemoFormatError(
        f"{path}: cfjax_format_version={version}, this cfjax reads version {FORMAT_VERSION}")
  file_env = _attr(path, data, "env_name", str)
  if env_name is not None and file_env != env_name:
    raise DemoFormatError(f"{path}: env_name={file_env!r}, expected env_name={env_name!r}")
  _json_attr(path, data, "env_args")
  attrs = _json_attr(path, data, "cfjax_attrs")
  sizes = {name: _attr(path, data, name, int)
           for name in ("obs_size", "action_size", "instruction_length", "max_steps",
                        "num_demos", "total")}
  for name, want in (("obs_size", obs_size), ("action_size", action_size)):
    if want is not None and sizes[name] != want:
      raise DemoFormatError(f"{path}: {name}={sizes[name]}, expected {name}={want}")
  for name in ("obs_size", "action_size", "instruction_length", "max_steps", "num_demos"):
    if sizes[name] < 0:
      raise DemoFormatError(f"{path}: /data.{name}={sizes[name]} must be >= 0")
  control_hz = _attr(path, data, "control_hz", float)

  indexed = []
  for name in data.keys():
    m = _DEMO_RE.match(name)
    if m is not None:
      indexed.append((int(m.group(1)), name))
  indexed.sort()
  if len(indexed) != sizes["num_demos"]:
    raise DemoFormatError(
        f"{path}: /data has {len(indexed)} demo_<i> groups, but num_demos={sizes['num_demos']}")

  n, t = len(indexed), sizes["max_steps"]
  d_obs, d_act, w = sizes["obs_size"], sizes["action_size"], sizes["instruction_length"]
  obs = np.zeros((n, t, d_obs), np.float32)
  actions = np.zeros((n, t, d_act), np.float32)
  instruction = np.zeros((n, w), np.int32)
  length = np.zeros((n,), np.int32)
  success = np.zeros((n,), bool)
  final_obs = None
  has_final = None
  obs_dtype = act_dtype = None
  for i, (_, name) in enumerate(indexed):
    g = data[name]
    if not isinstance(g, h5py.Group):
      raise DemoFormatError(f"{path}: {g.name} must be a group, got {type(g).__name__}")
    num = _attr(path, g, "num_samples", int)
    if not 0 <= num <= t:
      raise DemoFormatError(
          f"{path}: {g.name}.num_samples={num} is outside [0, max_steps={t}]")
    success[i] = _attr(path, g, "success", bool)
    for ds_name in ("obs", "actions"):
      if ds_name in g and isinstance(g[ds_name], h5py.Dataset) and g[ds_name].ndim >= 1 \
          and g[ds_name].shape[0] != num:
        raise DemoFormatError(
            f"{path}: {g[ds_name].name} has {g[ds_name].shape[0]} steps, but "
            f"{g.name}.num_samples={num}")
    o = _dataset(path, g, "obs", (num, d_obs), "f")
    a = _dataset(path, g, "actions", (num, d_act), "f")
    ins = _dataset(path, g, "instruction", (w,), "i")
    if obs_dtype is None:
      obs_dtype, act_dtype = o.dtype, a.dtype
      obs, actions = obs.astype(obs_dtype), actions.astype(act_dtype)
    elif o.dtype != obs_dtype or a.dtype != act_dtype:
      raise DemoFormatError(
          f"{path}: {g.name} has obs/actions dtypes {o.dtype}/{a.dtype}, but the earlier "
          f"episodes have {obs_dtype}/{act_dtype}")
    if np.any(ins < np.iinfo(np.int32).min) or np.any(ins > np.iinfo(np.int32).max):
      raise DemoFormatError(f"{path}: {g.name}/instruction={ins} does not fit int32")
    this_final = "final_obs" in g
    if has_final is None:
      has_final = this_final
      if has_final:
        final_obs = np.zeros((n, d_obs), obs_dtype)
    elif this_final != has_final:
      raise DemoFormatError(
          f"{path}: {g.name} {'has' if this_final else 'lacks'} final_obs, but the earlier "
          f"episodes {'lack' if this_final else 'have'} it (all episodes or none)")
    if has_final:
      final_obs[i] = _dataset(path, g, "final_obs", (d_obs,), "f")
    _check_episode_values(path, g, o, a, ins, final_obs[i] if has_final else None)
    obs[i, :num] = o
    actions[i, :num] = a
    instruction[i] = ins
    length[i] = num
  total = int(np.sum(length))
  if total != sizes["total"]:
    raise DemoFormatError(
        f"{path}: /data.total={sizes['total']}, but the episodes' num_samples sum to {total}")
  return DemoSet(obs=obs, actions=actions, instruction=instruction, length=length,
                 success=success, final_obs=final_obs, env_name=file_env,
                 control_hz=control_hz, attrs_json=json.dumps(attrs, sort_keys=True),
                 format_version=version)


# --------------------------------------------------------------------------------------------
# Batched generation with the env's scripted expert.


def _episode_keys(key, num: int):
  """Per-episode (reset, expert) keys ``[num]`` each, independent of the batch size."""
  keys = jax.random.split(key, num)
  return (jax.vmap(lambda k: jax.random.fold_in(k, 0))(keys),
          jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys))


def _select(alive, new, old):
  alive = jnp.reshape(alive, alive.shape + (1,) * (new.ndim - alive.ndim))
  return jnp.where(alive, new, old)


def _demo_record(state, nstate, action, alive):
  """One step's bookkeeping: the record of step t and the state frozen after done."""
  rec_obs = _select(alive, state.obs, jnp.zeros_like(state.obs))
  rec_act = _select(alive, action, jnp.zeros_like(action))
  state = jax.tree.map(functools.partial(_select, alive), nstate, state)
  alive_next = alive & ~(nstate.done > 0.5)
  return state, alive_next, (rec_obs, rec_act, alive)


def _demo_result(state0, final, obs, act, alive):
  """Time-major records ``[T, B, ...]`` -> the rollout's result dict (batch-major)."""
  return dict(
      obs=jnp.swapaxes(obs, 0, 1), actions=jnp.swapaxes(act, 0, 1),
      length=jnp.sum(alive, axis=0).astype(jnp.int32),
      success=final.info["success"] > 0.5,
      instruction=state0.info["instruction"].astype(jnp.int32),
      final_obs=final.obs)


def make_demo_rollout(env, batch_size: int, loop: str = "scan"):
  """Returns ``rollout(reset_keys [B], expert_keys [B]) -> dict`` for ``env``.

  ``loop="scan"``: one jitted ``lax.scan`` over ``env.horizon`` control steps of
  ``B = batch_size`` envs batched by ``vmap``. ``loop="host"``: the steps run from Python
  over the env's shared jitted batched step (``cfjax.rollouts.batched_env``) and a jitted
  expert, so on CPU the env is compiled once for demos, training rollouts and evaluation
  alike. Both give the same result. An episode is recorded until ``state.done`` is set (that
  step included), after which its state is frozen. The result holds ``obs [B, T, obs]`` and
  ``actions [B, T, A]`` (zero after the episode), ``length [B] int32``, ``success [B] bool``
  and ``instruction [B, W]`` from the final / reset states, and ``final_obs [B, obs]``.
  """
  if loop not in DEMO_LOOPS:
    raise ValueError(f"loop must be one of {DEMO_LOOPS}, got {loop!r}")
  horizon = int(env.horizon)
  expert_step = jax.vmap(env.expert)

  def expert_keys_at(expert_keys, t):
    return jax.vmap(jax.random.fold_in, (0, None))(expert_keys, t)

  if loop == "host":
    from cfjax import rollouts  # pylint: disable=import-outside-toplevel
    env_fns = rollouts.batched_env(env)
    expert = jax.jit(lambda state, keys, t: expert_step(state, expert_keys_at(keys, t)))
    record, result = jax.jit(_demo_record), jax.jit(_demo_result)

    def host_rollout(reset_keys, expert_keys):
      chex.assert_shape([reset_keys, expert_keys], (batch_size,) + reset_keys.shape[1:])
      state0 = state = env_fns.reset(reset_keys)
      alive = jnp.ones((batch_size,), bool)
      records = []
      for t in range(horizon):
        action = expert(state, expert_keys, jnp.asarray(t, jnp.int32))
        state, alive, rec = record(state, env_fns.step(state, action), action, alive)
        records.append(rec)
      obs, act, alive_t = (jnp.stack(x) for x in zip(*records))
      return result(state0, state, obs, act, alive_t)

    return host_rollout

  def rollout(reset_keys, expert_keys):
    chex.assert_shape([reset_keys, expert_keys], (batch_size,) + reset_keys.shape[1:])
    state0 = jax.vmap(env.reset)(reset_keys)

    def body(carry, t):
      state, alive = carry  # alive [B]: the episode has not finished before step t
      action = expert_step(state, expert_keys_at(expert_keys, t))
      state, alive_next, rec = _demo_record(state, jax.vmap(env.step)(state, action), action,
                                            alive)
      return (state, alive_next), rec

    alive0 = jnp.ones((batch_size,), bool)
    (final, _), (obs, act, alive) = jax.lax.scan(
        body, (state0, alive0), jnp.arange(horizon, dtype=jnp.int32))
    return _demo_result(state0, final, obs, act, alive)

  return jax.jit(rollout)


DEMO_LOOPS = ("scan", "host")
_cached_demo_rollout = functools.lru_cache(maxsize=4)(make_demo_rollout)


def generate_demos(env, key, num_episodes: int, *, batch_size: int, keep: str = "success",
                   env_name: Optional[str] = None,
                   attrs: Optional[Mapping[str, Any]] = None, loop: str = "scan") -> DemoSet:
  """Rolls out ``env.expert`` for ``num_episodes`` episodes, batched, and keeps the demos.

  Episodes run in batches of ``batch_size`` through one compiled rollout (a jitted ``lax.scan``
  over ``env.horizon`` steps of vmapped ``reset``/``expert``/``step``); the last batch is padded
  and its extra episodes discarded. Episode i's keys derive from ``split(key, num_episodes)[i]``,
  so the episodes do not depend on ``batch_size``.

  Args:
    env: a brax ``Env`` with ``horizon``, ``expert(state, key) -> action [A]``, ``control_hz``
      and ``state.info["instruction"|"success"]`` (docs/interfaces.md).
    key: PRNG key.
    num_episodes: episodes to roll out (attempted), >= 1.
    batch_size: envs per batch, >= 1.
    keep: ``"success"`` keeps only successful episodes, ``"all"`` keeps every episode.
    env_name: name recorded in the set (default: ``env.name`` if present, else the class name).
    attrs: extra free-form attributes to record.
    loop: ``"scan"`` (one compiled program) or ``"host"`` (:func:`make_demo_rollout`).

  Returns:
    A numpy DemoSet of the kept episodes, ``T = env.horizon``. Its attrs record
    ``num_attempted``, ``num_kept``, ``kept_fraction``, ``success_rate``, ``keep`` and the
    generating ``seed`` (the key's data); the kept fraction is also logged at INFO level.
  """
  for name, value in (("num_episodes", num_episodes), ("batch_size", batch_size)):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
      raise ValueError(f"{name} must be an int >= 1, got {value!r}")
  if keep not in _KEEP_CHOICES:
    raise ValueError(f"keep must be one of {_KEEP_CHOICES}, got {keep!r}")
  for name in ("horizon", "expert", "reset", "step"):
    if not hasattr(env, name):
      raise ValueError(f"env {type(env).__name__} has no {name!r}; see docs/interfaces.md")
  horizon = env.horizon
  if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
    raise ValueError(f"env.horizon must be an int >= 1, got {horizon!r}")
  num_episodes, batch_size = int(num_episodes), int(batch_size)

  try:
    hash(env)
  except TypeError:
    rollout = make_demo_rollout(env, batch_size, loop)
  else:  # reuse the compiled rollout across calls with the same env and batch size
    rollout = _cached_demo_rollout(env, batch_size, loop)
  num_batches = math.ceil(num_episodes / batch_size)
  reset_keys, expert_keys = _episode_keys(key, num_episodes)
  # Padding episodes of the last batch reuse earlier keys; they are discarded below.
  order = np.arange(num_batches * batch_size) % num_episodes
  reset_keys, expert_keys = reset_keys[order], expert_keys[order]
  parts = []
  for b in range(num_batches):
    sl = slice(b * batch_size, (b + 1) * batch_size)
    parts.append(jax.device_get(rollout(reset_keys[sl], expert_keys[sl])))
  out = {k: np.concatenate([p[k] for p in parts])[:num_episodes] for k in parts[0]}
  if out["obs"].ndim != 3 or out["actions"].ndim != 3:
    raise ValueError(
        f"env must give obs [obs] and actions [A] per env; got batched obs {out['obs'].shape} "
        f"and actions {out['actions'].shape}")

  success = out["success"]
  kept = success if keep == "success" else np.ones_like(success)
  num_kept = int(np.sum(kept))
  seed = np.asarray(jax.random.key_data(key)).tolist()
  info = dict(attrs or {})
  info.update(
      num_attempted=num_episodes, num_kept=num_kept, kept_fraction=num_kept / num_episodes,
      success_rate=float(np.mean(success)), keep=keep, seed=seed, batch_size=batch_size)
  logger.info("generate_demos: kept %d of %d episodes (%.1f%%; success rate %.1f%%)",
              num_kept, num_episodes, 100.0 * num_kept / num_episodes,
              100.0 * float(np.mean(success)))
  if num_kept == 0:
    logger.warning("generate_demos: no episode was kept (keep=%r); the set is empty", keep)
  name = env_name if env_name is not None else getattr(env, "name", type(env).__name__)
  return make_demo_set(
      obs=out["obs"][kept], actions=out["actions"][kept], instruction=out["instruction"][kept],
      length=out["length"][kept], success=success[kept], final_obs=out["final_obs"][kept],
      env_name=str(name), control_hz=float(getattr(env, "control_hz", 0.0)),
      attrs=json.loads(json.dumps(info, default=_json_default)))


# --------------------------------------------------------------------------------------------
# Chunk-pair sampling (DESIGN.md §2).


@struct.dataclass
class ChunkPairBatch:
  """Consecutive chunk windows (k-1, k) starting at ``t - S`` and ``t`` of one episode.

  Axis 1 indexes the window: 0 is the older window (start ``t - S``), 1 the newer (start ``t``).

  Attributes:
    obs: ``[B, 2, obs]`` observation at each window start.
    history: ``[B, 2, p, A]`` the p actions before each window start, oldest first
      (``a_{s-p}, ..., a_{s-1}``), zero before the episode start.
    history_mask: ``[B, 2, p]`` float32, 1 where the history entry exists (time >= 0).
    target: ``[B, 2, L, A]`` expert actions ``a_s, ..., a_{s+L-1}``, zero past the episode end.
    target_mask: ``[B, 2, L]`` float32, 1 where the target step is inside the episode.
    instruction: ``[B, W] int32``.
    episode: ``[B] int32`` episode index (-1 where no valid pair exists; traced use only).
    t: ``[B] int32`` start of the newer window (-1 likewise).
  """

  obs: jax.Array
  history: jax.Array
  history_mask: jax.Array
  target: jax.Array
  target_mask: jax.Array
  instruction: jax.Array
  episode: jax.Array
  t: jax.Array


def _check_spec(spec, p, batch_size=None):
  if not isinstance(spec, ChunkSpec):
    raise ValueError(f"spec must be a cfjax.chunking.ChunkSpec, got {spec!r}")
  if isinstance(p, bool) or not isinstance(p, (int, np.integer)) or p < 0:
    raise ValueError(f"p (history length) must be an int >= 0, got {p!r}")
  if batch_size is not None and (isinstance(batch_size, bool)
                                 or not isinstance(batch_size, (int, np.integer))
                                 or batch_size < 1):
    raise ValueError(f"batch_size must be an int >= 1, got {batch_size!r}")


def _window(obs, actions, length, start, chunk_len: int, p: int):
  """One window of one episode: obs [obs], history [p, A] + mask, target [L, A] + mask."""
  num_steps = actions.shape[0]
  hist_t = start - p + jnp.arange(p)
  hist_valid = hist_t >= 0
  history = actions[jnp.clip(hist_t, 0, num_steps - 1)] * hist_valid[:, None]
  tgt_t = start + jnp.arange(chunk_len)
  tgt_valid = tgt_t < length
  target = actions[jnp.clip(tgt_t, 0, num_steps - 1)] * tgt_valid[:, None]
  return (obs[start], history, hist_valid.astype(jnp.float32), target,
          tgt_valid.astype(jnp.float32))


def slice_chunk_pair(demos: DemoSet, episode, t, spec: ChunkSpec, p: int) -> ChunkPairBatch:
  """The window pair (starts ``t - S`` and ``t``) of one episode; vmap it over (episode, t).

  Args:
    demos: the demonstrations (jax arrays), ``obs [N, T, obs]``, ``actions [N, T, A]``.
    episode: ``[] int32`` episode index.
    t: ``[] int32`` start of the newer window, ``S <= t < length[episode]``.
    spec: chunk geometry (static).
    p: history length (static).

  Returns:
    A ChunkPairBatch without the batch axis: ``obs [2, obs]``, ``history [2, p, A]``,
    ``history_mask [2, p]``, ``target [2, L, A]``, ``target_mask [2, L]``,
    ``instruction [W]``, ``episode []``, ``t []``.
  """
  chex.assert_rank([episode, t], 0)
  obs_e, act_e, len_e = demos.obs[episode], demos.actions[episode], demos.length[episode]
  starts = jnp.stack([t - spec.S, t])
  o, h, hm, g, gm = jax.vmap(_window, (None, None, None, 0, None, None))(
      obs_e, act_e, len_e, starts, spec.L, p)
  return ChunkPairBatch(obs=o, history=h, history_mask=hm, target=g, target_mask=gm,
                        instruction=demos.instruction[episode], episode=episode, t=t)


def _check_has_pairs(length, spec: ChunkSpec) -> None:
  lengths = np.asarray(length)
  if not np.any(lengths > spec.S):
    raise ValueError(
        f"no episode can give a chunk pair: every length <= S={spec.S} (lengths "
        f"{lengths.tolist()[:10]}{'...' if lengths.size > 10 else ''}, N={lengths.size}); "
        "a pair needs length > S")


def num_chunk_pairs(length, spec: ChunkSpec):
  """Valid pair start times per episode, ``max(length - S, 0)`` (``[N]``, same array type)."""
  return (length - spec.S).clip(min=0)


def sample_chunk_pairs(key, demos: DemoSet, spec: ChunkSpec, p: int,
                       batch_size: int) -> ChunkPairBatch:
  """Samples ``batch_size`` pairs of consecutive chunk windows, uniformly over all valid pairs.

  A pair is an (episode, t) with ``S <= t < length``; every such pair is equally likely (so
  episodes are weighted by their ``length - S``), sampled with replacement. Episodes with
  ``length <= S`` give none. Pure and jittable with ``spec``, ``p`` and ``batch_size`` static.

  Args:
    key: PRNG key.
    demos: DemoSet with ``obs [N, T, obs]``, ``actions [N, T, A]``, ``instruction [N, W]``,
      ``length [N]`` (numpy or jax arrays).
    spec: chunk geometry (L, O, S = L - O).
    p: history length, >= 0.
    batch_size: B, >= 1.

  Returns:
    ChunkPairBatch with leading axis B (see its docstring for the shapes).

  Raises:
    ValueError: if no episode is longer than S (checked when ``demos.length`` is concrete; when
      traced, such a batch has all-zero masks and ``episode = t = -1``), or on bad arguments.
  """
  _check_spec(spec, p, batch_size)
  chex.assert_rank([demos.obs, demos.actions, demos.instruction, demos.length], [3, 3, 2, 1])
  chex.assert_equal_shape_prefix([demos.obs, demos.actions, demos.instruction, demos.length], 1)
  chex.assert_equal_shape_prefix([demos.obs, demos.actions], 2)
  if not isinstance(demos.length, jax.core.Tracer):
    _check_has_pairs(demos.length, spec)
  arrays = DemoSet(obs=jnp.asarray(demos.obs), actions=jnp.asarray(demos.actions),
                   instruction=jnp.asarray(demos.instruction).astype(jnp.int32),
                   length=jnp.asarray(demos.length).astype(jnp.int32), success=demos.success)
  counts = num_chunk_pairs(arrays.length, spec)  # [N]
  cum = jnp.cumsum(counts)  # [N]
  total = cum[-1] if counts.shape[0] else jnp.zeros((), jnp.int32)
  u = jax.random.randint(key, (batch_size,), 0, jnp.maximum(total, 1))  # [B]
  episode = jnp.clip(jnp.searchsorted(cum, u, side="right"), 0, max(counts.shape[0] - 1, 0))
  episode = episode.astype(jnp.int32)
  t = (spec.S + u - (cum[episode] - counts[episode])).astype(jnp.int32)
  batch = jax.vmap(slice_chunk_pair, (None, 0, 0, None, None))(arrays, episode, t, spec, p)
  valid = total > 0
  return batch.replace(
      history_mask=batch.history_mask * valid, target_mask=batch.target_mask * valid,
      episode=jnp.where(valid, batch.episode, -1), t=jnp.where(valid, batch.t, -1))


def make_chunk_pair_sampler(demos: DemoSet, spec: ChunkSpec, p: int, batch_size: int):
  """Validates ``demos`` once and returns a jitted ``sample(key) -> ChunkPairBatch``.

  The demonstration arrays are moved to the device once and passed to the compiled sampler as
  arguments (not baked into it as constants).

  Raises:
    ValueError: on invalid demos, or if no episode is longer than ``spec.S``.
  """
  _check_spec(spec, p, batch_size)
  check_demos(demos.as_numpy())
  _check_has_pairs(demos.length, spec)
  arrays = demos.as_jax()
  jitted = jax.jit(sample_chunk_pairs, static_argnums=(2, 3, 4))

  def sample(key) -> ChunkPairBatch:
    return jitted(key, arrays, spec, p, batch_size)

  return sample


__all__ = [
    "FORMAT_VERSION", "DemoFormatError", "DemoFileNotFoundError", "DemoSet", "make_demo_set",
    "check_demos", "select_episodes", "save_demos", "load_demos", "make_demo_rollout",
    "generate_demos", "ChunkPairBatch", "slice_chunk_pair", "num_chunk_pairs",
    "sample_chunk_pairs", "make_chunk_pair_sampler",
]

