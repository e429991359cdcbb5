"""Demonstrations on disk: an HDF5 file (through h5py) in robomimic's layout, one group per
episode holding only its valid steps::

  /data                                  group
    attrs  cfjax_format_version = 2      int; 1 is read too (see instruction); a file without it,
                                         or with another value, is refused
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
      instruction  [num_samples, instruction_length]  int, the tokens in force at each step
                                         (version 1: [instruction_length], one per episode)
      final_obs    [obs_size]                  float (optional; all episodes or none)

It differs from robomimic in that ``obs`` is one dataset rather than a group of modality keys,
and ``rewards``/``dones``/``states``/``next_obs`` are not stored. :func:`save_demos` writes
atomically (:func:`cfjax.fileio.atomic_path`); :func:`load_demos` validates everything above and
raises :class:`DemoFormatError` (a ``ValueError``) naming the file, the bad value and what was
expected.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
from typing import Optional

from cfjax import _platform  # noqa: F401  (sets XLA_FLAGS before jax is imported)

import h5py
import numpy as np

from cfjax import fileio
from cfjax.data.demos import FORMAT_VERSION, READABLE_VERSIONS, DemoSet, check_demos

__all__ = [
  "FORMAT_VERSION",
  "MAX_ABS_VALUE",
  "DemoFormatError",
  "DemoFileNotFoundError",
  "save_demos",
  "load_demos",
]

_DEMO_RE = re.compile(r"^demo_(\d+)$")


class DemoFormatError(ValueError):
  """A demonstration file is unreadable, malformed, or not what the caller expected."""


class DemoFileNotFoundError(FileNotFoundError, ValueError):
  """The demonstration file does not exist (caught by both ``FileNotFoundError`` and
  ``ValueError`` handlers)."""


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

  The HDF5 file is built in memory, then written to a temporary file in the same folder by a
  plain Python write, fsynced and moved over ``path`` with ``os.replace``: a full disk is an
  ``OSError`` of that write (h5py writing to a full disk itself crashed the process), the
  temporary file is removed, and an existing file at ``path`` is untouched.

  Args:
    path: destination file path; its folder must exist.
    demos: the demonstrations (validated with :func:`check_demos` first).
  """
  demos = demos.as_numpy()
  check_demos(demos)
  buffer = io.BytesIO()
  with h5py.File(buffer, "w") as f:
    _write_demos(f, demos)
  # mkstemp makes 0600; the file gets the usual permissions (0666 less the umask).
  with fileio.atomic_path(path, mode=fileio.FILE_MODE) as tmp, open(tmp, "wb") as out:
    out.write(buffer.getbuffer())


def _write_demos(f, demos: DemoSet) -> None:
  """Writes the /data group of ``demos`` (numpy arrays) into the open h5py file ``f``."""
  data = f.create_group("data")
  data.attrs["cfjax_format_version"] = FORMAT_VERSION
  data.attrs["env_name"] = demos.env_name
  data.attrs["env_args"] = json.dumps(
    {"env_name": demos.env_name, "type": "cfjax", "env_kwargs": {"control_hz": demos.control_hz}}
  )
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
    arrays = {
      "obs": demos.obs[i, :n],
      "actions": demos.actions[i, :n],
      "instruction": demos.instruction[i, :n],
    }
    if demos.final_obs is not None:
      arrays["final_obs"] = demos.final_obs[i]
    for name, value in arrays.items():
      g.create_dataset(name, data=value)
    g.attrs["sha256"] = _episode_digest(arrays)


def _attr(path, obj, name, kind):
  """Reads attribute ``name`` of h5py object ``obj`` as Python type ``kind``."""
  if name not in obj.attrs:
    raise DemoFormatError(f"{path}: {obj.name} has no attribute {name!r}")
  value = obj.attrs[name]
  if kind is str:
    if isinstance(value, bytes):
      value = value.decode("utf-8")
    if not isinstance(value, str):
      raise DemoFormatError(f"{path}: attribute {obj.name}.{name}={value!r} must be a string")
    return value
  value = np.asarray(value)
  if value.shape != ():
    raise DemoFormatError(
      f"{path}: attribute {obj.name}.{name} must be a scalar, got shape {value.shape}"
    )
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
    raise DemoFormatError(
      f"{path}: attribute {obj.name}.{name} is not JSON ({e}): {text!r}"
    ) from None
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
      "(num_samples and the obs_size/action_size/instruction_length of /data)"
    )
  ok = np.issubdtype(ds.dtype, np.floating) if kind == "f" else np.issubdtype(ds.dtype, np.integer)
  if not ok:
    want = "floating point" if kind == "f" else "integer"
    raise DemoFormatError(f"{path}: {ds.name} has dtype {ds.dtype}, expected {want}")
  value = ds[()]
  if kind == "f" and not np.all(np.isfinite(value)):
    bad = np.argwhere(~np.isfinite(value))
    first = tuple(int(i) for i in bad[0])
    raise DemoFormatError(
      f"{path}: {ds.name} has {len(bad)} non-finite value(s), first at index {first}: "
      f"{value[first]}; expected finite values"
    )
  return value


def load_demos(
  path,
  *,
  env_name: Optional[str] = None,
  obs_size: Optional[int] = None,
  action_size: Optional[int] = None,
) -> DemoSet:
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
      f"{type(e).__name__}: {e}"
    ) from e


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
        "written (a damaged or edited file); regenerate or restore it"
      )
  for name in ("obs", "actions", "final_obs"):
    value = arrays.get(name)
    if value is not None and value.size and not np.max(np.abs(value)) <= MAX_ABS_VALUE:
      raise DemoFormatError(
        f"{path}: {g.name}/{name} holds {float(np.max(np.abs(value))):.3g}, beyond the "
        f"±{MAX_ABS_VALUE:g} any cfjax env observes or takes (a damaged file?)"
      )


def _read_demos(path, f, *, env_name, obs_size, action_size) -> DemoSet:
  if "data" not in f or not isinstance(f["data"], h5py.Group):
    raise DemoFormatError(f"{path}: has no /data group; not a cfjax/robomimic demonstration file")
  data = f["data"]
  version, file_env, attrs, sizes, control_hz = _read_header(
    path, data, env_name=env_name, obs_size=obs_size, action_size=action_size
  )
  names = _episode_groups(path, data, sizes["num_demos"])
  arrays = _read_episodes(path, data, names, sizes, version)
  total = int(np.sum(arrays["length"]))
  if total != sizes["total"]:
    raise DemoFormatError(
      f"{path}: /data.total={sizes['total']}, but the episodes' num_samples sum to {total}"
    )
  return DemoSet(
    **arrays,
    env_name=file_env,
    control_hz=control_hz,
    attrs_json=json.dumps(attrs, sort_keys=True),
    format_version=FORMAT_VERSION,  # in memory, every version reads into the current layout
  )


def _read_header(path, data, *, env_name, obs_size, action_size):
  """The attributes of /data: ``(version, env_name, attrs, sizes, control_hz)``, checked."""
  if "cfjax_format_version" not in data.attrs:
    raise DemoFormatError(
      f"{path}: /data has no 'cfjax_format_version' attribute; expected "
      f"cfjax_format_version={FORMAT_VERSION} (was this file written by cfjax.data.save_demos?)"
    )
  version = _attr(path, data, "cfjax_format_version", int)
  if version not in READABLE_VERSIONS:
    raise DemoFormatError(
      f"{path}: cfjax_format_version={version}, this cfjax reads versions "
      f"{' and '.join(map(str, READABLE_VERSIONS))}"
    )
  file_env = _attr(path, data, "env_name", str)
  if env_name is not None and file_env != env_name:
    raise DemoFormatError(f"{path}: env_name={file_env!r}, expected env_name={env_name!r}")
  _json_attr(path, data, "env_args")
  attrs = _json_attr(path, data, "cfjax_attrs")
  sizes = {
    name: _attr(path, data, name, int)
    for name in ("obs_size", "action_size", "instruction_length", "max_steps", "num_demos", "total")
  }
  for name, want in (("obs_size", obs_size), ("action_size", action_size)):
    if want is not None and sizes[name] != want:
      raise DemoFormatError(f"{path}: {name}={sizes[name]}, expected {name}={want}")
  for name in ("obs_size", "action_size", "instruction_length", "max_steps", "num_demos"):
    if sizes[name] < 0:
      raise DemoFormatError(f"{path}: /data.{name}={sizes[name]} must be >= 0")
  control_hz = _attr(path, data, "control_hz", float)
  return version, file_env, attrs, sizes, control_hz


def _episode_groups(path, data, num_demos: int) -> list[str]:
  """Names of the demo_<i> members of /data, sorted by i; their count must be ``num_demos``."""
  indexed = []
  for name in data.keys():
    m = _DEMO_RE.match(name)
    if m is not None:
      indexed.append((int(m.group(1)), name))
  indexed.sort()
  if len(indexed) != num_demos:
    raise DemoFormatError(
      f"{path}: /data has {len(indexed)} demo_<i> groups, but num_demos={num_demos}"
    )
  return [name for _, name in indexed]


def _read_episodes(path, data, names, sizes, version: int) -> dict:
  """The padded arrays (DemoSet fields ``obs`` .. ``final_obs``) of the episode groups."""
  n, t = len(names), sizes["max_steps"]
  d_obs, d_act, w = sizes["obs_size"], sizes["action_size"], sizes["instruction_length"]
  obs = np.zeros((n, t, d_obs), np.float32)
  actions = np.zeros((n, t, d_act), np.float32)
  instruction = np.zeros((n, t, w), np.int32)
  length = np.zeros((n,), np.int32)
  success = np.zeros((n,), bool)
  final_obs = None
  has_final = None
  obs_dtype = act_dtype = None
  for i, name in enumerate(names):
    g = data[name]
    num, success[i], o, a, ins = _read_episode(path, g, t, d_obs, d_act, w, version)
    if obs_dtype is None:
      obs_dtype, act_dtype = o.dtype, a.dtype
      obs, actions = obs.astype(obs_dtype), actions.astype(act_dtype)
    elif o.dtype != obs_dtype or a.dtype != act_dtype:
      raise DemoFormatError(
        f"{path}: {g.name} has obs/actions dtypes {o.dtype}/{a.dtype}, but the earlier "
        f"episodes have {obs_dtype}/{act_dtype}"
      )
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
        f"episodes {'lack' if this_final else 'have'} it (all episodes or none)"
      )
    if has_final:
      final_obs[i] = _dataset(path, g, "final_obs", (d_obs,), "f")
    _check_episode_values(path, g, o, a, ins, final_obs[i] if has_final else None)
    obs[i, :num] = o
    actions[i, :num] = a
    instruction[i, :num] = ins if ins.ndim == 2 else ins[None]  # version 1: one per episode
    length[i] = num
  return dict(
    obs=obs,
    actions=actions,
    instruction=instruction,
    length=length,
    success=success,
    final_obs=final_obs,
  )


def _read_episode(path, g, t: int, d_obs: int, d_act: int, w: int, version: int):
  """``(num_samples, success, obs, actions, instruction)`` of one demo_<i> group, checked."""
  if not isinstance(g, h5py.Group):
    raise DemoFormatError(f"{path}: {g.name} must be a group, got {type(g).__name__}")
  num = _attr(path, g, "num_samples", int)
  if not 0 <= num <= t:
    raise DemoFormatError(f"{path}: {g.name}.num_samples={num} is outside [0, max_steps={t}]")
  success = _attr(path, g, "success", bool)
  for ds_name in ("obs", "actions"):
    if (
      ds_name in g
      and isinstance(g[ds_name], h5py.Dataset)
      and g[ds_name].ndim >= 1
      and g[ds_name].shape[0] != num
    ):
      raise DemoFormatError(
        f"{path}: {g[ds_name].name} has {g[ds_name].shape[0]} steps, but {g.name}.num_samples={num}"
      )
  o = _dataset(path, g, "obs", (num, d_obs), "f")
  a = _dataset(path, g, "actions", (num, d_act), "f")
  ins = _dataset(path, g, "instruction", (w,) if version == 1 else (num, w), "i")
  return num, success, o, a, ins
