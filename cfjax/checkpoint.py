"""Atomic, self-describing Orbax checkpoints for cfjax runs (docs/design.md §7: step-numbered
Orbax folders plus a JSON config).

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

What ``meta`` and ``layout`` hold and how they are compared with a run lives in
:mod:`cfjax.checkpoint_meta` (:func:`make_meta`, :func:`expect_from`,
:class:`CheckpointMismatchError`, :data:`REQUIRED_META_FIELDS`, :data:`MATCH_FIELDS` are
re-exported here); the atomic file writes in :mod:`cfjax.fileio`.
"""

from __future__ import annotations

import contextlib
import logging
import os
import pathlib
import re
import shutil
import time
from typing import Any, Callable, Iterable, Mapping, Sequence

import jax
import numpy as np
import orbax.checkpoint as ocp

from cfjax import errors
from cfjax import fileio
from cfjax import run_folder
from cfjax.checkpoint_meta import (
  MATCH_FIELDS,
  REQUIRED_META_FIELDS,
  CheckpointMismatchError,
  check_int,
  check_match,
  check_target_leaves,
  expect_from,
  make_meta,
  stamp_meta,
  state_layout,
)

__all__ = [
  "CheckpointCorruptError",
  "CheckpointMismatchError",
  "DEFAULT_STAGES",
  "MATCH_FIELDS",
  "REQUIRED_META_FIELDS",
  "RunCheckpoints",
  "close",
  "expect_from",
  "good_steps",
  "latest",
  "make_meta",
  "open_run_checkpoints",
  "restore",
  "restore_latest",
  "save",
  "set_orbax_log_level",
]

DEFAULT_STAGES = ("bc", "bc_final", "awac", "awac_final")
FINAL_SUFFIX = "_final"
_STAGE_RE = re.compile(r"[a-z][a-z0-9_]*\Z")
_ITEMS = ("state", "meta", "layout")
_COMMIT_FILE = "commit_success.txt"  # orbax atomicity_types.COMMIT_SUCCESS_FILE
_STEP_METADATA_FILE = "_CHECKPOINT_METADATA"
_QUARANTINE = "_quarantine"
_TRASH = "_trash"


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
    self.directory = run_folder.RunFolder(run_dir).checkpoints
    self.max_to_keep = max_to_keep
    self.stages = stages
    self._managers: dict[str, ocp.CheckpointManager] = {}

  def __repr__(self) -> str:
    return (
      f"RunCheckpoints({str(self.directory)!r}, max_to_keep={self.max_to_keep}, "
      f"stages={self.stages})"
    )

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


def open_run_checkpoints(
  run_dir: os.PathLike | str,
  *,
  max_to_keep: int = 3,
  stages: Sequence[str] = DEFAULT_STAGES,
  create: bool = True,
) -> RunCheckpoints:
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
  max_to_keep = check_int("max_to_keep", max_to_keep, 1)
  if isinstance(stages, str):
    raise ValueError(f"stages must be a sequence of stage names, got the string {stages!r}")
  stages = tuple(stages)
  if not stages:
    raise ValueError("stages must name at least one stage")
  for stage in stages:
    if not isinstance(stage, str) or not _STAGE_RE.match(stage):
      raise ValueError(
        f"stage names must match [a-z][a-z0-9_]* (e.g. 'bc', 'bc_final'), got {stage!r}"
      )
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
      step_dir, f"no orbax commit marker {_COMMIT_FILE}: the save never finished"
    )
  missing = [name for name in (_STEP_METADATA_FILE, *_ITEMS) if not (step_dir / name).exists()]
  if missing:
    raise CheckpointCorruptError(step_dir, f"missing {', '.join(missing)}")
  mgr = manager.orbax_manager(stage)
  try:
    items = mgr.restore(
      step, args=ocp.args.Composite(meta=ocp.args.JsonRestore(), layout=ocp.args.JsonRestore())
    )
    meta, layout = items["meta"], items["layout"]
  except Exception as e:  # pylint: disable=broad-except
    raise CheckpointCorruptError(
      step_dir, f"meta/layout unreadable ({type(e).__name__}: {str(e)[:200]})"
    ) from e
  if (
    not isinstance(meta, dict)
    or not isinstance(layout, dict)
    or not isinstance(layout.get("leaves"), list)
  ):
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


def restore(
  manager: RunCheckpoints,
  step: int,
  target_pytree: Any,
  *,
  expect: Mapping[str, Any] | None = None,
  stage: str | None = None,
  read_meta: Callable[[dict], dict] | None = None,
) -> tuple[Any, dict]:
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
    read_meta: the stored meta as this code reads it, compared with ``expect`` (e.g. a config
      field added since the checkpoint was written set to what it meant then); None: as stored.

  Returns:
    ``(state, meta)``: the restored pytree (same structure as ``target_pytree``) and the
    stored meta.
  """
  stage = _resolve_stage(manager, stage)
  step = check_int("step", step, 0)
  if expect is not None and not isinstance(expect, Mapping):
    raise ValueError(f"expect must be a mapping of meta fields, got {type(expect).__name__}")
  check_target_leaves(target_pytree)
  step_dir = manager.step_dir(stage, step)
  if not step_dir.is_dir():
    raise ValueError(
      f"no checkpoint at step {step} of stage {stage!r} ({step_dir}); good steps: "
      f"{good_steps(manager, stage)}"
    )
  manager.orbax_manager(stage).reload()
  meta, layout = _read_json_items(manager, stage, step)
  check_match(step_dir, read_meta(meta) if read_meta else meta, layout, target_pytree, expect)
  # orbax restores into np.ndarray but not into numpy scalars: ask for 0-d arrays, convert back.
  orbax_target = jax.tree.map(
    lambda x: np.asarray(x) if isinstance(x, np.generic) else x, target_pytree
  )
  try:
    restored = manager.orbax_manager(stage).restore(
      step, args=ocp.args.Composite(state=ocp.args.StandardRestore(orbax_target))
    )
    state = restored["state"]
  except Exception as e:  # pylint: disable=broad-except
    raise CheckpointCorruptError(
      step_dir, f"state unreadable ({type(e).__name__}: {str(e)[:300]})"
    ) from e
  state = jax.tree.map(
    lambda t, x: np.asarray(x, dtype=t.dtype)[()] if isinstance(t, np.generic) else x,
    target_pytree,
    state,
  )
  return state, meta


def restore_latest(
  manager: RunCheckpoints,
  target_pytree: Any,
  *,
  expect: Mapping[str, Any] | None = None,
  stage: str | None = None,
  read_meta: Callable[[dict], dict] | None = None,
) -> tuple[int, Any, dict] | None:
  """Restores the newest checkpoint of a stage that reads back, falling back past corrupt ones.

  Mismatches (wrong env, sizes, geometry, shapes) are not skipped: they raise, since an older
  step of the same run would not match either. A step whose arrays do not read back is moved
  to ``checkpoints/_quarantine`` (kept for inspection), so a later :func:`save` of that step
  is not refused.

  Args:
    manager, target_pytree, expect, read_meta: as :func:`restore`.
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
      state, meta = restore(
        manager, step, target_pytree, expect=expect, stage=stage, read_meta=read_meta
      )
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
    "moved incomplete checkpoint folder %s to %s before saving step %d", src, dst, step
  )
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
  fileio.fsync_dir(manager.stage_dir(stage))
  _empty_trash(manager)
  manager.orbax_manager(stage).reload()


def _check_free_space(manager: RunCheckpoints, stage: str, step: int, state_pytree) -> None:
  """Refuses a save the disk has no room for, before Orbax starts: TensorStore's asynchronous
  writers report a full disk as a burst of tracebacks from their threads. A step folder takes
  about the state's raw size plus ~30 kB (measured: 745 kB for a 721 kB smoke BC state), and
  the writers need room for their temporary files too: 1.5 times the raw size plus 256 kB must
  be free."""
  sizes = (getattr(leaf, "nbytes", None) for leaf in jax.tree.leaves(state_pytree))
  need = int(1.5 * sum(int(n) for n in sizes if n is not None)) + (1 << 18)
  folder = manager.stage_dir(stage)
  free = shutil.disk_usage(folder).free
  if free < need:
    raise errors.WriteError(
      f"cannot write the {stage} checkpoint of step {step} in {folder}: no space left on the "
      f"device (it needs about {need / 1e6:.1f} MB, {free / 1e6:.1f} MB are free); free space "
      "there (or lower --keep), then --resume (the checkpoints already written stay)"
    )


@contextlib.contextmanager
def _orbax_silenced():
  """Orbax's worker threads log each failed write at ERROR through absl; the caller reports
  the failure itself, so for the block :data:`_LOG_FILTER` drops every orbax record (other
  absl records still pass)."""
  level = _LOG_FILTER.level
  _LOG_FILTER.level = logging.CRITICAL + 1
  try:
    yield
  finally:
    _LOG_FILTER.level = level


def save(
  manager: RunCheckpoints, step: int, *, stage: str, state_pytree: Any, meta: Mapping[str, Any]
) -> pathlib.Path:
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
  step = check_int("step", step, 0)
  meta = stamp_meta(meta, stage=stage, step=step)
  layout = state_layout(state_pytree)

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
      f"({manager.step_dir(stage, existing)}); steps must increase, got step={step}"
    )
  if moved:
    mgr.reload()

  _check_free_space(manager, stage, step, state_pytree)
  try:
    with _orbax_silenced():  # a failed write is one error below, not a log line per thread
      saved = mgr.save(
        step,
        args=ocp.args.Composite(
          state=ocp.args.StandardSave(state_pytree),
          meta=ocp.args.JsonSave(meta),
          layout=ocp.args.JsonSave(layout),
        ),
      )
      mgr.wait_until_finished()
  except Exception as e:  # noqa: BLE001  (Orbax wraps OS errors in ValueError and others)
    reason = fileio.write_failure(e)
    if reason is None:
      raise
    # The writers' orphaned tasks would each log "Task exception was never retrieved" as the
    # process ends; the error below says it once.
    logging.getLogger("asyncio").setLevel(logging.CRITICAL)
    for leftover in manager.stage_dir(stage).glob(f"{step}.orbax-checkpoint-tmp*"):
      shutil.rmtree(leftover, ignore_errors=True)
    raise errors.WriteError(
      f"cannot write the {stage} checkpoint of step {step} in {manager.stage_dir(stage)}: "
      f"{reason}; free space there (or lower --keep, or fix its permissions), then --resume "
      "(the checkpoints already written stay)"
    ) from None
  step_dir = manager.step_dir(stage, step)
  if not saved or not step_dir.is_dir():
    raise RuntimeError(
      f"orbax did not save step {step} of stage {stage!r} in {manager.stage_dir(stage)} "
      f"(its steps: {list(mgr.all_steps())})"
    )
  fileio.fsync_tree(step_dir)
  fileio.fsync_dir(manager.stage_dir(stage))
  _collect_garbage(manager, stage, step)
  return step_dir
