"""Atomic, self-describing Orbax checkpoints for cfjax runs (DESIGN.md §7).

A run keeps one Orbax ``CheckpointManager`` per training stage, each over its own
step-numbered folder tree, plus a JSON ``meta`` that says what the checkpoint was written for::

  run_dir/checkpoints/<stage>/<step>/
      state/    the state pytree (orbax StandardSave: jax/numpy arrays, python scalars, PRNG keys)
      meta/     JSON: env, observation/action size, chunk geometry, p, network config, the full run
                config (see :func:`make_meta`), plus ``stage``, ``step`` and ``cfjax_version``
      layout/   JSON: every state leaf's path, shape and dtype, checked before restoring
      _CHECKPOINT_METADATA, commit_success.txt      (written by orbax)
  run_dir/checkpoints/_quarantine/<stage>-<step>-<ns>/   incomplete folders moved aside by save
  run_dir/checkpoints/_trash/                           old checkpoints being deleted

Stages are ordered (default :data:`DEFAULT_STAGES`: ``bc``, ``bc_final``, ``awac``,
``awac_final``). Each stage has its own step counter, so AWAC may count from 0 again after BC.
"The last good checkpoint of the latest stage" is the newest good step of the last stage in that
order that has one: :func:`latest` with ``stage=None``. Stages named ``*_final`` keep every
checkpoint (no ``max_to_keep``): save the end of BC as ``stage="bc_final"`` and it is never
deleted, however many ``bc`` or ``awac`` checkpoints follow.

Atomicity (verified against orbax-checkpoint 0.12.13, local file systems): orbax writes a step
into ``<step>.orbax-checkpoint-tmp``, writes ``commit_success.txt`` into it and then renames it to
``<step>``. A save killed before the rename leaves only the tmp folder, which orbax and this
module ignore (and orbax overwrites when that step is saved again). Saves here are always
synchronous (the managers run with async checkpointing off, and :func:`save` also calls
``wait_until_finished``), and after the rename :func:`save` fsyncs every file and folder of the
step, so a crash or power loss after :func:`save` returns cannot lose it. Old checkpoints beyond
``max_to_keep`` are deleted by :func:`save` itself, by an atomic rename into ``_trash`` followed
by the delete (orbax's own deleter removes files in place, so a kill mid-delete would leave a
half-deleted folder that still carries its commit marker). A step folder counts as
*good* only if it has orbax's commit marker, its metadata file, its three items and readable
``meta``/``layout`` JSON; :func:`latest` and :func:`good_steps` skip anything else, and
:func:`restore` refuses it with :class:`CheckpointCorruptError`.

PRNG keys: typed keys (``jax.random.key``) are saved and restored natively by orbax 0.12
(restore into a target that holds a typed key of the same impl); raw ``uint32`` key data
(``jax.random.key_data`` / legacy ``PRNGKey``) works too, as any array. The two are not
interchangeable: restoring one into the other is refused as a shape mismatch.

Python ``int``/``float``/``bool`` leaves are saved as 0-d scalars and come back as what the
target holds (python scalars for python scalars, jax arrays for jax arrays). Functions and other
objects are refused: checkpoints hold arrays only, the network is rebuilt from ``meta``.

Garbled array data is only found when the arrays are read: :func:`restore` then raises
:class:`CheckpointCorruptError`, and :func:`restore_latest` falls back to the next older step.

Typical trainer use::

  ckpts = ck.open_run_checkpoints(run_dir, max_to_keep=3)
  meta = ck.make_meta(env=..., observation_size=..., action_size=..., spec=spec,
                      history_length=p, network=net_cfg, run_config=cfg)
  found = ck.restore_latest(ckpts, init_state, expect=ck.expect_from(meta))
  if found is not None:
    step, state, stored_meta = found     # stored_meta["stage"]: where to continue
  ...
  ck.save(ckpts, step, stage="bc", state_pytree=state, meta=meta)
  ck.save(ckpts, step, stage="bc_final", state_pytree=state, meta=meta)   # end of BC, kept

Logging: orbax logs dozens of INFO lines per save through absl. Importing this module installs a
filter on the ``absl`` logger that drops orbax's records below WARNING (others' absl records pass
untouched); :func:`set_orbax_log_level` changes the threshold.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import pathlib
import re
import shutil
import tempfile
import time
from typing import Any, Iterable, Mapping, Sequence

import cfjax  # noqa: F401  (sets XLA flags before jax is imported)

import jax
import numpy as np
import orbax.checkpoint as ocp

__all__ = [
    "CheckpointCorruptError", "CheckpointMismatchError", "DEFAULT_STAGES", "MATCH_FIELDS",
    "REQUIRED_META_FIELDS", "RunCheckpoints", "close", "expect_from", "good_steps", "latest",
    "make_meta", "open_run_checkpoints", "read_json", "restore", "restore_latest", "save",
    "set_orbax_log_level", "write_json_atomic",
]

DEFAULT_STAGES = ("bc", "bc_final", "awac", "awac_final")
FINAL_SUFFIX = "_final"
# Fields every checkpoint's meta must carry (make_meta builds them).
REQUIRED_META_FIELDS = (
    "env", "observation_size", "action_size", "chunk", "history_length", "network",
    "run_config")
# Fields that must agree to resume training or to evaluate a checkpoint with a given setup.
MATCH_FIELDS = (
    "env", "observation_size", "action_size", "chunk", "history_length", "network")
# Fields save() writes itself.
_RESERVED_META_FIELDS = ("stage", "step", "cfjax_version")

_STAGE_RE = re.compile(r"[a-z][a-z0-9_]*\Z")
_ITEMS = ("state", "meta", "layout")
_COMMIT_FILE = "commit_success.txt"      # orbax atomicity_types.COMMIT_SUCCESS_FILE
_STEP_METADATA_FILE = "_CHECKPOINT_METADATA"
_QUARANTINE = "_quarantine"
_TRASH = "_trash"
_MAX_LISTED = 10


class CheckpointMismatchError(ValueError):
  """A checkpoint was written for another setup (meta fields or state shapes differ).

  Attributes:
    path: the step folder.
    differences: one human-readable line per differing field or leaf.
  """

  def __init__(self, path: os.PathLike | str, header: str, differences: Sequence[str]):
    self.path = pathlib.Path(path)
    self.differences = tuple(differences)
    super().__init__(f"{header}: " + "; ".join(self.differences))


class CheckpointCorruptError(ValueError):
  """A checkpoint folder is incomplete or unreadable (missing or garbled files).

  Attributes:
    path: the step folder.
  """

  def __init__(self, path: os.PathLike | str, reason: str):
    self.path = pathlib.Path(path)
    self.reason = reason
    super().__init__(f"checkpoint {self.path} is corrupt or incomplete: {reason}")


# --------------------------------------------------------------------------------------------
# Logging.


class _OrbaxLogFilter(logging.Filter):
  """Drops orbax's absl records below ``level``; everything else passes."""

  def __init__(self, level: int):
    super().__init__()
    self.level = level

  def filter(self, record: logging.LogRecord) -> bool:
    if record.levelno >= self.level:
      return True
    path = record.pathname.replace("\\", "/")
    return "/orbax/" not in path


_LOG_FILTER = _OrbaxLogFilter(logging.WARNING)
logging.getLogger("absl").addFilter(_LOG_FILTER)


def set_orbax_log_level(level: int = logging.WARNING) -> None:
  """Sets the lowest level of orbax's log records that reach the console.

  Args:
    level: a ``logging`` level; ``logging.INFO`` (or lower) shows everything orbax logs (subject
      to absl's own verbosity), the default ``logging.WARNING`` only its warnings and errors.
  """
  if isinstance(level, bool) or not isinstance(level, int):
    raise ValueError(f"level must be a logging level (int), got {level!r}")
  _LOG_FILTER.level = level


# --------------------------------------------------------------------------------------------
# JSON helpers.


def _jsonable(obj: Any, where: str) -> Any:
  """Converts ``obj`` to plain JSON types (dicts with str keys, lists, str, numbers, None)."""
  if obj is None or isinstance(obj, (bool, str, int, float)):
    return obj
  if isinstance(obj, np.generic):
    return _jsonable(obj.item(), where)
  if isinstance(obj, (np.ndarray, jax.Array)):
    return _jsonable(np.asarray(obj).tolist(), where)
  if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
    return {f.name: _jsonable(getattr(obj, f.name), f"{where}.{f.name}")
            for f in dataclasses.fields(obj)}
  if isinstance(obj, Mapping):
    out = {}
    for key, value in obj.items():
      if not isinstance(key, str):
        raise ValueError(
            f"{where} has a key {key!r} of type {type(key).__name__}; JSON keys must be str")
      out[key] = _jsonable(value, f"{where}.{key}")
    return out
  if isinstance(obj, (list, tuple)):
    return [_jsonable(v, f"{where}[{i}]") for i, v in enumerate(obj)]
  if isinstance(obj, os.PathLike):
    return os.fspath(obj)
  raise ValueError(
      f"{where} holds a {type(obj).__name__} ({str(obj)[:80]!r}); allowed in JSON: dict with "
      "str keys, list/tuple, str, int, float, bool, None, numpy scalars/arrays, dataclasses, "
      "paths")


def _fsync_dir(path: os.PathLike | str) -> None:
  try:
    fd = os.open(path, os.O_RDONLY)
  except OSError:
    return
  try:
    os.fsync(fd)
  except OSError:  # some file systems refuse fsync on directories
    pass
  finally:
    os.close(fd)


def _fsync_tree(root: pathlib.Path) -> None:
  """Flushes every file and folder under ``root`` (and ``root``'s entry in its parent)."""
  for dirpath, _, filenames in os.walk(root):
    for name in filenames:
      fd = os.open(os.path.join(dirpath, name), os.O_RDONLY)
      try:
        os.fsync(fd)
      finally:
        os.close(fd)
    _fsync_dir(dirpath)
  _fsync_dir(root.parent)


def write_json_atomic(path: os.PathLike | str, obj: Any, *, indent: int | None = 2
                      ) -> pathlib.Path:
  """Writes ``obj`` as JSON to ``path`` atomically: temp file, fsync, ``os.replace``.

  Readers see either the old file or the complete new one, never a partial write. The parent
  folder is created if needed and fsynced after the rename.

  Args:
    path: destination file.
    obj: JSON-able value (dataclasses such as ``ChunkSpec``, tuples, numpy scalars and paths are
      converted; anything else raises ``ValueError`` naming where it sits).
    indent: ``json.dump`` indent.

  Returns:
    The destination path.
  """
  path = pathlib.Path(path)
  data = json.dumps(_jsonable(obj, path.name), indent=indent, sort_keys=False) + "\n"
  return write_text_atomic(path, data)


def write_text_atomic(path: os.PathLike | str, text: str) -> pathlib.Path:
  """Writes ``text`` (UTF-8) to ``path`` atomically: temp file, fsync, ``os.replace``.

  Readers see either the old file or the complete new one, never a partial write. The parent
  folder is created if needed and fsynced after the rename. Returns the destination path.
  """
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
  try:
    with os.fdopen(fd, "w", encoding="utf-8") as f:
      f.write(text)
      f.flush()
      os.fsync(f.fileno())
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.unlink(tmp)
    raise
  _fsync_dir(path.parent)
  return path


def read_json(path: os.PathLike | str) -> Any:
  """Reads a JSON file; a garbled file raises ``ValueError`` naming the path.

  Raises:
    FileNotFoundError: no file at ``path``.
    ValueError: the file is not valid JSON.
  """
  path = pathlib.Path(path)
  text = path.read_text(encoding="utf-8")
  try:
    return json.loads(text)
  except json.JSONDecodeError as e:
    raise ValueError(f"{path} is not valid JSON: {e}") from None


# --------------------------------------------------------------------------------------------
# Meta.


def _check_int(name: str, value: Any, minimum: int) -> int:
  if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
    raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
  return int(value)


def make_meta(*, env: str, observation_size: int, action_size: int, spec: Any,
              history_length: int, network: Mapping[str, Any], run_config: Mapping[str, Any],
              **extra: Any) -> dict:
  """Builds the meta dict :func:`save` requires (field names shared with ``expect``).

  Args:
    env: environment name (``envs.make`` name).
    observation_size: observation vector size.
    action_size: action size A.
    spec: the chunk geometry, a ``cfjax.chunking.ChunkSpec`` or a mapping with ``L``, ``O``, ``d``.
    history_length: p.
    network: the config that rebuilds the networks (JSON-able).
    run_config: the full run config (JSON-able).
    **extra: further JSON-able fields, stored as given.

  Returns:
    ``{"env", "observation_size", "action_size", "chunk": {"L", "O", "d"}, "history_length",
    "network", "run_config", **extra}`` in plain JSON types.
  """
  if not isinstance(env, str) or not env:
    raise ValueError(f"env must be a non-empty str, got {env!r}")
  if isinstance(spec, Mapping):
    missing = [k for k in ("L", "O", "d") if k not in spec]
    if missing:
      raise ValueError(f"spec mapping must have keys L, O, d; missing {missing} in {dict(spec)}")
    chunk = {k: _check_int(f"spec.{k}", spec[k], 0) for k in ("L", "O", "d")}
  elif all(hasattr(spec, k) for k in ("L", "O", "d")):
    chunk = {k: _check_int(f"spec.{k}", getattr(spec, k), 0) for k in ("L", "O", "d")}
  else:
    raise ValueError(f"spec must be a ChunkSpec or a mapping with L, O, d; got {spec!r}")
  for name, value in (("network", network), ("run_config", run_config)):
    if not isinstance(value, Mapping):
      raise ValueError(f"{name} must be a mapping (a JSON-able config), got {type(value).__name__}")
  clash = sorted(set(extra) & (set(REQUIRED_META_FIELDS) | set(_RESERVED_META_FIELDS)))
  if clash:
    raise ValueError(f"extra meta fields {clash} clash with fields make_meta/save set")
  meta = {
      "env": env,
      "observation_size": _check_int("observation_size", observation_size, 1),
      "action_size": _check_int("action_size", action_size, 1),
      "chunk": chunk,
      "history_length": _check_int("history_length", history_length, 0),
      "network": network,
      "run_config": run_config,
      **extra,
  }
  return _jsonable(meta, "meta")


def expect_from(meta: Mapping[str, Any], fields: Iterable[str] = MATCH_FIELDS) -> dict:
  """The ``expect`` dict for :func:`restore`: ``meta``'s values of ``fields``.

  Raises:
    ValueError: a field is not in ``meta``.
  """
  fields = tuple(fields)
  missing = [f for f in fields if f not in meta]
  if missing:
    raise ValueError(f"meta lacks fields {missing}; it has {sorted(meta)}")
  return {f: meta[f] for f in fields}


_ABSENT = object()


def _same(a: Any, b: Any) -> bool:
  """JSON-value equality where True != 1 (``==`` alone would call them equal)."""
  if isinstance(a, bool) or isinstance(b, bool):
    return type(a) is type(b) and a == b
  if isinstance(a, list) and isinstance(b, list):
    return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
  if isinstance(a, dict) and isinstance(b, dict):
    return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
  return a == b


def _diff(stored: Any, expected: Any, field: str, top: bool = False) -> list[str]:
  """Lines naming each field where ``stored`` and ``expected`` differ (dicts recursed)."""
  if isinstance(stored, dict) and isinstance(expected, dict):
    keys = list(expected) if top else sorted(set(stored) | set(expected))
    out = []
    for key in keys:
      name = f"{field}.{key}" if field else key
      out += _diff(stored.get(key, _ABSENT), expected.get(key, _ABSENT), name)
    return out
  if stored is _ABSENT:
    return [f"checkpoint has no {field}, this run is {field}={expected!r}"]
  if expected is _ABSENT:
    return [f"checkpoint was written for {field}={stored!r}, this run has no {field}"]
  if _same(stored, expected):
    return []
  return [f"checkpoint was written for {field}={stored!r}, this run is {field}={expected!r}"]


# --------------------------------------------------------------------------------------------
# State layout.


def _leaf_info(leaf: Any) -> tuple[tuple[int, ...], str, bool]:
  """(shape, dtype name, is_prng_key) of an array, scalar or ShapeDtypeStruct."""
  dtype = getattr(leaf, "dtype", None)
  if dtype is None:
    dtype = np.asarray(leaf).dtype
  shape = tuple(int(s) for s in getattr(leaf, "shape", np.shape(leaf)))
  is_key = bool(jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key))
  return shape, str(dtype), is_key


_ALLOWED_LEAVES = (jax.Array, np.ndarray, np.generic, bool, int, float)


def _layout(state_pytree: Any) -> dict:
  """JSON layout of a state pytree: leaf path -> shape, dtype (refuses non-array leaves)."""
  leaves, treedef = jax.tree_util.tree_flatten_with_path(state_pytree)
  if not leaves:
    raise ValueError("state_pytree has no array leaves; nothing to checkpoint")
  out = []
  for path, leaf in leaves:
    name = jax.tree_util.keystr(path)
    if not isinstance(leaf, _ALLOWED_LEAVES):
      raise ValueError(
          f"state_pytree leaf {name} is a {type(leaf).__name__}; allowed leaves: jax/numpy "
          "arrays (PRNG keys included) and python int/float/bool. Checkpoints hold arrays "
          "only; rebuild functions and modules from the meta config")
    shape, dtype, _ = _leaf_info(leaf)
    out.append({"path": name, "shape": list(shape), "dtype": dtype})
  return {"leaves": out, "treedef": str(treedef)}


def _check_target_leaves(target: Any) -> None:
  for path, leaf in jax.tree_util.tree_flatten_with_path(target)[0]:
    if not isinstance(leaf, (*_ALLOWED_LEAVES, jax.ShapeDtypeStruct)):
      raise ValueError(
          f"target_pytree leaf {jax.tree_util.keystr(path)} is a {type(leaf).__name__}; "
          "allowed: jax/numpy arrays, jax.ShapeDtypeStruct, python int/float/bool")


def _layout_differences(stored: Mapping[str, Any], target: Any) -> list[str]:
  """Lines naming each leaf where the stored layout and the target pytree disagree."""
  stored_leaves = {d["path"]: (tuple(d["shape"]), d["dtype"]) for d in stored["leaves"]}
  target_leaves = {}
  for path, leaf in jax.tree_util.tree_flatten_with_path(target)[0]:
    shape, dtype, _ = _leaf_info(leaf)
    target_leaves[jax.tree_util.keystr(path)] = (shape, dtype)
  lines = []
  for name, (shape, dtype) in stored_leaves.items():
    if name not in target_leaves:
      lines.append(f"leaf {name} ({dtype}{list(shape)}) is in the checkpoint but not in the "
                   "target")
      continue
    t_shape, t_dtype = target_leaves[name]
    keyish = dtype.startswith("key<") or t_dtype.startswith("key<")
    if t_shape != shape or (keyish and t_dtype != dtype):
      lines.append(f"leaf {name}: checkpoint has shape {shape} ({dtype}), target has shape "
                   f"{t_shape} ({t_dtype})")
  for name, (shape, dtype) in target_leaves.items():
    if name not in stored_leaves:
      lines.append(f"leaf {name} ({dtype}{list(shape)}) is in the target but not in the "
                   "checkpoint")
  if len(lines) > _MAX_LISTED:
    lines = lines[:_MAX_LISTED] + [f"... and {len(lines) - _MAX_LISTED} more"]
  return lines


# --------------------------------------------------------------------------------------------
# The run's managers.


class RunCheckpoints:
  """The checkpoints of one run: one orbax ``CheckpointManager`` per stage, opened lazily.

  Use the module functions (:func:`save`, :func:`latest`, :func:`restore`, ...) on it; it is
  also a context manager that closes the orbax managers on exit.

  Attributes:
    run_dir: the run folder.
    directory: ``run_dir/checkpoints``.
    max_to_keep: checkpoints kept per non-final stage.
    stages: the allowed stages, earliest first.
  """

  def __init__(self, run_dir: pathlib.Path, max_to_keep: int, stages: tuple[str, ...]):
    self.run_dir = run_dir
    self.directory = run_dir / "checkpoints"
    self.max_to_keep = max_to_keep
    self.stages = stages
    self._managers: dict[str, ocp.CheckpointManager] = {}

  def __repr__(self) -> str:
    return (f"RunCheckpoints({str(self.directory)!r}, max_to_keep={self.max_to_keep}, "
            f"stages={self.stages})")

  def __enter__(self) -> "RunCheckpoints":
    return self

  def __exit__(self, *exc) -> None:
    close(self)

  def check_stage(self, stage: Any) -> str:
    if stage not in self.stages:
      raise ValueError(f"stage must be one of {self.stages}, got {stage!r}")
    return stage

  def stage_dir(self, stage: str) -> pathlib.Path:
    return self.directory / self.check_stage(stage)

  def keeps_all(self, stage: str) -> bool:
    """True for ``*_final`` stages, whose checkpoints are never deleted."""
    return self.check_stage(stage).endswith(FINAL_SUFFIX)

  def step_dir(self, stage: str, step: int) -> pathlib.Path:
    return self.stage_dir(stage) / str(step)

  def orbax_manager(self, stage: str) -> ocp.CheckpointManager:
    """The stage's orbax manager (created, with its folder, on first use)."""
    if stage not in self._managers:
      # max_to_keep is applied by save() itself (atomic rename, then delete): orbax's own
      # deleter rmtrees step folders in place, so a kill mid-deletion would leave a
      # half-deleted folder that still looks committed.
      options = ocp.CheckpointManagerOptions(
          max_to_keep=None,
          save_interval_steps=1,
          create=True,
          enable_async_checkpointing=False,
      )
      self._managers[stage] = ocp.CheckpointManager(self.stage_dir(stage), options=options)
    return self._managers[stage]

  def step_folders(self, stage: str) -> list[int]:
    """Steps of every committed-looking ``<step>`` folder of ``stage`` (good or not), ascending."""
    folder = self.stage_dir(stage)
    if not folder.is_dir():
      return []
    return sorted(int(p.name) for p in folder.iterdir() if p.name.isdigit() and p.is_dir())


def open_run_checkpoints(run_dir: os.PathLike | str, *, max_to_keep: int = 3,
                         stages: Sequence[str] = DEFAULT_STAGES,
                         create: bool = True) -> RunCheckpoints:
  """Opens (and by default creates) the checkpoint tree of a run.

  Args:
    run_dir: the run folder; checkpoints live in ``run_dir/checkpoints/<stage>/<step>``.
    max_to_keep: how many checkpoints each stage keeps (the newest); ``*_final`` stages keep all.
    stages: allowed stage names, earliest first (lowercase identifiers); their order defines
      "the latest stage" for :func:`latest` and :func:`restore` with ``stage=None``.
    create: create ``run_dir/checkpoints`` if missing; with False a missing folder raises
      ``FileNotFoundError`` (for evaluators that must not invent an empty run).

  Returns:
    A :class:`RunCheckpoints`.
  """
  max_to_keep = _check_int("max_to_keep", max_to_keep, 1)
  if isinstance(stages, str):
    raise ValueError(f"stages must be a sequence of stage names, got the string {stages!r}")
  stages = tuple(stages)
  if not stages:
    raise ValueError("stages must name at least one stage")
  for stage in stages:
    if not isinstance(stage, str) or not _STAGE_RE.match(stage):
      raise ValueError(
          f"stage names must match [a-z][a-z0-9_]* (e.g. 'bc', 'bc_final'), got {stage!r}")
  if len(set(stages)) != len(stages):
    raise ValueError(f"stages must be unique, got {stages}")
  run_dir = pathlib.Path(run_dir).absolute()  # orbax refuses relative paths
  manager = RunCheckpoints(run_dir, max_to_keep, stages)
  if create:
    manager.directory.mkdir(parents=True, exist_ok=True)
  elif not manager.directory.is_dir():
    raise FileNotFoundError(f"no checkpoint folder {manager.directory}")
  return manager


def close(manager: RunCheckpoints) -> None:
  """Waits for and closes the run's orbax managers (they reopen lazily if used again)."""
  for mgr in manager._managers.values():  # pylint: disable=protected-access
    mgr.wait_until_finished()
    mgr.close()
  manager._managers.clear()  # pylint: disable=protected-access


# --------------------------------------------------------------------------------------------
# Reading.


def _read_json_items(manager: RunCheckpoints, stage: str, step: int) -> tuple[dict, dict]:
  """(meta, layout) of a step; raises CheckpointCorruptError if the folder is not good."""
  step_dir = manager.step_dir(stage, step)
  if not step_dir.is_dir():
    raise CheckpointCorruptError(step_dir, "the folder does not exist")
  if not (step_dir / _COMMIT_FILE).is_file():
    raise CheckpointCorruptError(
        step_dir, f"no orbax commit marker {_COMMIT_FILE}: the save never finished")
  missing = [name for name in (_STEP_METADATA_FILE, *_ITEMS)
             if not (step_dir / name).exists()]
  if missing:
    raise CheckpointCorruptError(step_dir, f"missing {', '.join(missing)}")
  mgr = manager.orbax_manager(stage)
  try:
    items = mgr.restore(step, args=ocp.args.Composite(
        meta=ocp.args.JsonRestore(), layout=ocp.args.JsonRestore()))
    meta, layout = items["meta"], items["layout"]
  except Exception as e:  # pylint: disable=broad-except
    raise CheckpointCorruptError(
        step_dir, f"meta/layout unreadable ({type(e).__name__}: {str(e)[:200]})") from e
  if not isinstance(meta, dict) or not isinstance(layout, dict) or not isinstance(
      layout.get("leaves"), list):
    raise CheckpointCorruptError(step_dir, "meta/layout JSON does not have the expected form")
  return meta, layout


def _good_desc(manager: RunCheckpoints, stage: str) -> Iterable[tuple[int, dict, dict]]:
  """Yields (step, meta, layout) for the good steps of ``stage``, newest first."""
  steps = manager.step_folders(stage)
  if not steps:
    return
  manager.orbax_manager(stage).reload()
  for step in reversed(steps):
    try:
      meta, layout = _read_json_items(manager, stage, step)
    except CheckpointCorruptError:
      continue
    yield step, meta, layout


def good_steps(manager: RunCheckpoints, stage: str) -> list[int]:
  """The steps of ``stage`` whose folders are good (committed, complete, readable), ascending."""
  manager.check_stage(stage)
  return sorted(step for step, _, _ in _good_desc(manager, stage))


def latest(manager: RunCheckpoints, stage: str | None = None) -> tuple[int, dict] | None:
  """The newest good checkpoint of ``stage``, or of the latest stage that has one.

  Args:
    manager: from :func:`open_run_checkpoints`.
    stage: a stage name, or None for the last stage (in ``manager.stages`` order) that has a good
      checkpoint.

  Returns:
    ``(step, meta)`` (``meta["stage"]`` names the stage), or None when there is none. Interrupted
    saves (orbax tmp folders) and incomplete or unreadable step folders are skipped.
  """
  stages = [manager.check_stage(stage)] if stage is not None else list(reversed(manager.stages))
  for s in stages:
    for step, meta, _ in _good_desc(manager, s):
      return step, meta
  return None


def _resolve_stage(manager: RunCheckpoints, stage: str | None) -> str:
  if stage is not None:
    return manager.check_stage(stage)
  found = latest(manager)
  if found is None:
    raise ValueError(f"no good checkpoint of any stage {manager.stages} in {manager.directory}")
  return found[1]["stage"]


def restore(manager: RunCheckpoints, step: int, target_pytree: Any, *,
            expect: Mapping[str, Any] | None = None,
            stage: str | None = None) -> tuple[Any, dict]:
  """Restores a checkpoint into the structure, shapes and placement of ``target_pytree``.

  Checks, in order: the folder is good (else :class:`CheckpointCorruptError`); every field of
  ``expect`` equals the stored meta (nested dicts compared field by field; else
  :class:`CheckpointMismatchError` naming each field with stored and expected values); the
  target's leaves have the stored paths and shapes (else :class:`CheckpointMismatchError` naming
  each leaf and both shapes). Then orbax reads the arrays; a failure there (garbled data files)
  raises :class:`CheckpointCorruptError` naming the folder.

  Args:
    manager: from :func:`open_run_checkpoints`.
    step: the step to restore.
    target_pytree: a pytree like the saved one (concrete arrays, or ``jax.eval_shape`` structs);
      jax array leaves give the restored arrays' sharding.
    expect: meta fields that must match, e.g. ``expect_from(this_runs_meta)``.
    stage: the stage; None means the latest stage with a good checkpoint (as ``latest()``).

  Returns:
    ``(state, meta)``: the restored pytree (same structure as ``target_pytree``) and the meta.
  """
  stage = _resolve_stage(manager, stage)
  step = _check_int("step", step, 0)
  if expect is not None and not isinstance(expect, Mapping):
    raise ValueError(f"expect must be a mapping of meta fields, got {type(expect).__name__}")
  _check_target_leaves(target_pytree)
  step_dir = manager.step_dir(stage, step)
  if not step_dir.is_dir():
    raise ValueError(
        f"no checkpoint at step {step} of stage {stage!r} ({step_dir}); good steps: "
        f"{good_steps(manager, stage)}")
  manager.orbax_manager(stage).reload()
  meta, layout = _read_json_items(manager, stage, step)
  if expect:
    lines = _diff(meta, _jsonable(dict(expect), "expect"), "", top=True)
    if lines:
      raise CheckpointMismatchError(step_dir, f"checkpoint {step_dir} does not match this run",
                                    lines)
  lines = _layout_differences(layout, target_pytree)
  if lines:
    raise CheckpointMismatchError(
        step_dir, f"checkpoint {step_dir} does not fit the target pytree", lines)
  # orbax restores into np.ndarray but not into numpy scalars: ask for 0-d arrays, convert back.
  orbax_target = jax.tree.map(
      lambda x: np.asarray(x) if isinstance(x, np.generic) else x, target_pytree)
  try:
    restored = manager.orbax_manager(stage).restore(
        step, args=ocp.args.Composite(state=ocp.args.StandardRestore(orbax_target)))
    state = restored["state"]
  except Exception as e:  # pylint: disable=broad-except
    raise CheckpointCorruptError(
        step_dir, f"state unreadable ({type(e).__name__}: {str(e)[:300]})") from e
  state = jax.tree.map(
      lambda t, x: np.asarray(x, dtype=t.dtype)[()] if isinstance(t, np.generic) else x,
      target_pytree, state)
  return state, meta


def restore_latest(manager: RunCheckpoints, target_pytree: Any, *,
                   expect: Mapping[str, Any] | None = None,
                   stage: str | None = None) -> tuple[int, Any, dict] | None:
  """Restores the newest checkpoint of a stage that reads back, falling back past corrupt ones.

  Mismatches (wrong env, sizes, geometry, shapes) are not skipped: they raise, since an older
  step of the same run would not match either. A step whose arrays do not read back is moved
  to ``checkpoints/_quarantine`` (kept for inspection), so a later :func:`save` of that step
  is not refused.

  Args:
    manager, target_pytree, expect: as :func:`restore`.
    stage: the stage; None means the latest stage with a good checkpoint.

  Returns:
    ``(step, state, meta)``, or None when the stage has no good checkpoint that reads back.
  """
  if stage is None:
    found = latest(manager)
    if found is None:
      return None
    stage = found[1]["stage"]
  for step in reversed(good_steps(manager, stage)):
    try:
      state, meta = restore(manager, step, target_pytree, expect=expect, stage=stage)
    except CheckpointCorruptError as e:
      # Its meta reads but its arrays do not: out of the stage's tree with it, so that the
      # resumed run can save this step again (a readable-looking folder would block it).
      logging.getLogger(__name__).warning("skipping %s", e)
      _quarantine(manager, stage, step)
      manager.orbax_manager(stage).reload()
      continue
    return step, state, meta
  return None


# --------------------------------------------------------------------------------------------
# Writing.


def _quarantine(manager: RunCheckpoints, stage: str, step: int) -> pathlib.Path:
  """Moves an incomplete step folder out of the stage's tree (kept for inspection)."""
  src = manager.step_dir(stage, step)
  dst_dir = manager.directory / _QUARANTINE
  dst_dir.mkdir(parents=True, exist_ok=True)
  dst = dst_dir / f"{stage}-{step}-{time.time_ns()}"
  os.replace(src, dst)
  logging.getLogger(__name__).warning(
      "moved incomplete checkpoint folder %s to %s before saving step %d", src, dst, step)
  return dst


def _empty_trash(manager: RunCheckpoints) -> None:
  trash = manager.directory / _TRASH
  if trash.is_dir():
    for entry in trash.iterdir():
      shutil.rmtree(entry, ignore_errors=True)


def _collect_garbage(manager: RunCheckpoints, stage: str, newest: int) -> None:
  """Keeps the newest ``max_to_keep`` good steps of a non-final stage; deletes older folders.

  Each folder is first renamed into ``checkpoints/_trash`` (atomic: it stops being a step at
  once), then deleted.
  """
  if manager.keeps_all(stage):
    return
  kept = [newest]
  for step in reversed(manager.step_folders(stage)):
    if len(kept) == manager.max_to_keep:
      break
    if step < newest:
      try:
        _read_json_items(manager, stage, step)
      except CheckpointCorruptError:
        continue
      kept.append(step)
  oldest_kept = min(kept)
  trash = manager.directory / _TRASH
  doomed = [step for step in manager.step_folders(stage) if step < oldest_kept]
  if not doomed:
    return
  trash.mkdir(parents=True, exist_ok=True)
  for step in doomed:
    os.replace(manager.step_dir(stage, step), trash / f"{stage}-{step}-{time.time_ns()}")
  _fsync_dir(manager.stage_dir(stage))
  _empty_trash(manager)
  manager.orbax_manager(stage).reload()


def save(manager: RunCheckpoints, step: int, *, stage: str, state_pytree: Any,
         meta: Mapping[str, Any]) -> pathlib.Path:
  """Saves ``state_pytree`` and ``meta`` as step ``step`` of ``stage``; returns when durable.

  Steps must increase within a stage. Incomplete or unreadable folders at this step or later
  (left by a crash) are moved to ``checkpoints/_quarantine`` first, so a run resumed from an
  older good step can save over them; an existing *good* checkpoint at this step or later is
  never overwritten (``ValueError``). After the save the stage keeps its newest
  ``max_to_keep`` checkpoints (all of them for ``*_final`` stages).

  Args:
    manager: from :func:`open_run_checkpoints`.
    step: int >= 0.
    stage: one of ``manager.stages``.
    state_pytree: pytree of jax/numpy arrays (PRNG keys included) and python scalars, e.g.
      ``{"params": ..., "opt_state": ..., "key": ..., "step": ...}``.
    meta: JSON-able dict with at least :data:`REQUIRED_META_FIELDS` (build it with
      :func:`make_meta`); ``stage``, ``step`` and ``cfjax_version`` are added here.

  Returns:
    The committed step folder.
  """
  manager.check_stage(stage)
  step = _check_int("step", step, 0)
  if not isinstance(meta, Mapping):
    raise ValueError(f"meta must be a mapping, got {type(meta).__name__}")
  missing = [f for f in REQUIRED_META_FIELDS if f not in meta]
  if missing:
    raise ValueError(
        f"meta lacks required fields {missing} (required: {list(REQUIRED_META_FIELDS)}; build "
        "it with cfjax.checkpoint.make_meta)")
  meta = _jsonable(dict(meta), "meta")
  own = {"stage": stage, "step": step, "cfjax_version": cfjax.__version__}
  for key, value in own.items():
    if key in meta and meta[key] != value:
      raise ValueError(f"meta[{key!r}]={meta[key]!r} contradicts the saved {key}={value!r}")
  meta.update(own)
  layout = _layout(state_pytree)

  _empty_trash(manager)  # leftovers of a deletion that a crash interrupted
  mgr = manager.orbax_manager(stage)
  mgr.reload()
  moved = False
  for existing in manager.step_folders(stage):
    if existing < step:
      continue
    try:
      _read_json_items(manager, stage, existing)
    except CheckpointCorruptError:
      _quarantine(manager, stage, existing)
      moved = True
      continue
    raise ValueError(
        f"stage {stage!r} already has a good checkpoint at step {existing} "
        f"({manager.step_dir(stage, existing)}); steps must increase, got step={step}")
  if moved:
    mgr.reload()

  saved = mgr.save(step, args=ocp.args.Composite(
      state=ocp.args.StandardSave(state_pytree),
      meta=ocp.args.JsonSave(meta),
      layout=ocp.args.JsonSave(layout)))
  mgr.wait_until_finished()
  step_dir = manager.step_dir(stage, step)
  if not saved or not step_dir.is_dir():
    raise RuntimeError(
        f"orbax did not save step {step} of stage {stage!r} in {manager.stage_dir(stage)} "
        f"(its steps: {list(mgr.all_steps())})")
  _fsync_tree(step_dir)
  _fsync_dir(manager.stage_dir(stage))
  _collect_garbage(manager, stage, step)
  return step_dir
