"""Starting or resuming a run in its folder: the checks before anything is written,
config.json (and, on ``--resume``, the flags given against it), the folder's lock and the
provenance record of each start. :mod:`cfjax.pipeline` runs the stages after this.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import pathlib
import time
from typing import Any

import jax

from cfjax import config as config_lib
from cfjax import errors
from cfjax import fileio
from cfjax import flags
from cfjax import provenance
from cfjax import run_folder
from cfjax import run_env


def is_main_process() -> bool:
  """Process 0 writes the run folder's files (config, demos, logs, report); with
  ``--distributed`` every process runs the same program and Orbax coordinates checkpoints."""
  return jax.process_index() == 0


def default_out(config) -> str:
  """The run folder when ``--out`` is not given: ``runs/<env>-<preset>-s<seed>`` (relative to
  the working directory)."""
  return str(pathlib.Path("runs") / f"{config.env}-{config.preset}-s{config.seed}")


def _run_dir(config) -> pathlib.Path:
  """``--out`` (or :func:`default_out`) resolved once to an absolute path: Orbax refuses
  relative checkpoint paths, and a later ``chdir`` must not move the run."""
  return run_folder.RunFolder(config.out or default_out(config)).root


# Keys of config.json that describe the folder rather than configure the run.
_FOLDER_KEYS = ("out_given",)


def _resumed_config(config, run_dir: pathlib.Path, given) -> Any:
  """The stored config of ``run_dir`` with the allowed flags of this call applied; refuses a
  flag that conflicts with the stored run, naming it."""
  config_path = run_folder.RunFolder(run_dir).config
  if not config_path.is_file():
    raise errors.RunFolderError(
      f"--resume: no run to resume in {run_dir} (no config.json); start it without --resume"
    )
  try:
    on_disk = fileio.read_json(config_path)
    if not isinstance(on_disk, dict):
      raise ValueError("it does not hold a JSON object")
    stored = {k: v for k, v in on_disk.items() if k not in _FOLDER_KEYS}
    flags.check_stored(config_lib.TrainConfig, stored)  # field by field, types strict
    stored = flags.with_older_values(config_lib.TrainConfig, stored)
    stored.update(resume=True, out=str(run_dir))
    resumed = run_env.with_stored_physics(config_lib.TrainConfig(**stored))
    stored["env_options"] = resumed.env_options
  except (TypeError, ValueError, OSError) as e:
    raise errors.RunFolderError(
      f"--resume: {config_path} is not a valid run config ({e}); restore it or start a new "
      "run in another --out"
    ) from None
  wanted = run_env.with_resolved_physics(config).to_dict()
  changed = {
    k for k in frozenset(given or ()) - set(config_lib.RUN_LOCATION) if wanted[k] != stored[k]
  }
  conflicts = sorted(changed - set(config_lib.RESUME_MAY_CHANGE))
  if conflicts:
    listed = ", ".join(
      f"--{k.replace('_', '-')}={wanted[k]} (the run has {stored[k]!r})" for k in conflicts
    )
    raise errors.RunConfigError(
      f"--resume: {listed} conflict with the run in {run_dir}; drop them to resume it, or "
      f"start a new run in another --out. Flags that may change on resume: "
      + ", ".join("--" + k.replace("_", "-") for k in config_lib.RESUME_MAY_CHANGE)
    )
  if changed:
    resumed = config_lib.TrainConfig(**{**resumed.to_dict(), **{k: wanted[k] for k in changed}})
    if is_main_process():
      fileio.write_json_atomic(config_path, {**on_disk, **{k: wanted[k] for k in changed}})
  return resumed


def check_startable(config) -> None:
  """Refuses, before anything is written, a run that cannot start: an unknown env, env options
  its config does not accept, or a ``--demos`` file that does not exist."""
  try:
    run_env.check_env(config)
  except ValueError as e:
    raise errors.RunConfigError(str(e)) from None
  if config.demos and not pathlib.Path(config.demos).expanduser().is_file():
    raise errors.RunConfigError(f"--demos={config.demos!r}: no such file")


def _is_failed_start(run_dir: pathlib.Path) -> bool:
  """A folder whose start stopped before it made demos or checkpoints: safe to start over."""
  folder = run_folder.RunFolder(run_dir)
  has_checkpoint = folder.checkpoints.is_dir() and any(folder.checkpoints.glob("*/*"))
  return not folder.demos.exists() and not has_checkpoint


def prepare_run_dir(config, given=None) -> tuple[pathlib.Path, Any]:
  """Creates or reopens the run folder; on --resume the stored config is the run's config.

  A new run is checked (:func:`check_startable`) before its folder is written, and a folder
  left by a start that failed before any demos or checkpoint were saved is started over.
  ``given``: see :func:`cfjax.train.train`.
  """
  run_dir = _run_dir(config)
  if config.resume:
    config = _resumed_config(config, run_dir, given)
    check_startable(config)
    return run_dir, config
  check_startable(config)
  given_out = config.out
  config = run_env.with_resolved_physics(config)
  config = config_lib.TrainConfig(**{**config.to_dict(), "out": str(run_dir)})
  if not is_main_process():  # process 0 checks and writes the folder
    return run_dir, config
  config_path = run_folder.RunFolder(run_dir).config
  if config_path.exists() and not _is_failed_start(run_dir):
    raise errors.RunFolderError(
      f"{run_dir} already holds a run; pass --resume to continue it or choose another --out"
    )
  try:
    run_dir.mkdir(parents=True, exist_ok=True)
    fileio.write_json_atomic(config_path, {**config.to_dict(), "out_given": given_out})
  except OSError as e:
    raise errors.RunFolderError(
      f"cannot write the run folder {run_dir} (--out={given_out or default_out(config)!r}): "
      f"{e.strerror or e}"
    ) from None
  return run_dir, config


@contextlib.contextmanager
def run_lock(run_dir: pathlib.Path):
  """Holds an exclusive lock on ``run_dir/.lock`` for the run's life (``fcntl.flock``: the
  kernel drops it when the holder dies, so a stale lock never blocks a resume). A second run
  on the same folder stops at once, naming the holder's PID."""
  if not is_main_process():
    yield
    return
  path = run_folder.RunFolder(run_dir).lock
  handle = open(path, "a+", encoding="utf-8")  # noqa: SIM115  (held for the run's life)
  try:
    try:
      fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
      handle.seek(0)
      holder = handle.read().strip() or "unknown"
      raise errors.RunLockedError(
        f"{run_dir} is in use by another run (PID {holder}); wait for it to finish or stop "
        "it, then --resume"
      ) from None
    handle.seek(0)
    handle.truncate()
    handle.write(str(os.getpid()))
    handle.flush()
    yield
  finally:
    handle.close()  # releases the lock


def record_provenance(run_dir: pathlib.Path, resumed: bool) -> dict:
  """Appends this start's :func:`cfjax.provenance.describe` to ``provenance.json`` (a list,
  one entry per start or resume) and returns it."""
  record = {
    "resumed": bool(resumed),
    "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    **provenance.describe(),
  }
  path = run_folder.RunFolder(run_dir).provenance
  history = []
  if path.is_file():
    try:
      history = list(fileio.read_json(path))
    except (ValueError, TypeError):
      history = []  # a garbled record is replaced, never a reason to stop the run
  if is_main_process():
    fileio.write_json_atomic(path, history + [record])
  return record
