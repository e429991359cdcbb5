"""Atomic file writes and JSON helpers shared by checkpoints, logs, reports and demo files.

Every writer here follows one recipe (:func:`atomic_path`): write a temporary file in the
destination's folder, fsync it, ``os.replace`` it over the destination, fsync the folder.
Readers see either the old file or the complete new one, never a partial write, and a crash or
power loss after the call returns cannot lose it. If anything fails, the temporary file is
removed and an existing destination is untouched.

JSON goes through :func:`jsonable`, which turns dataclasses (``ChunkSpec``, configs), tuples,
numpy scalars/arrays and paths into plain JSON values and refuses anything else with an error
naming where it sits.
"""

from __future__ import annotations

import contextlib
import errno
import dataclasses
import json
import os
import pathlib
import tempfile
from typing import Any, Iterator, Mapping

import jax
import numpy as np

__all__ = [
  "atomic_path",
  "fsync_dir",
  "fsync_tree",
  "jsonable",
  "read_json",
  "write_json_atomic",
  "write_text_atomic",
]


def jsonable(obj: Any, where: str) -> Any:
  """Converts ``obj`` to plain JSON types (dicts with str keys, lists, str, numbers, None).

  Args:
    obj: the value.
    where: what ``obj`` is, for error messages (e.g. ``"meta"``; nested values extend it).

  Raises:
    ValueError: a value of another type, or a non-str dict key, naming where it sits.
  """
  if obj is None or isinstance(obj, (bool, str, int, float)):
    return obj
  if isinstance(obj, np.generic):
    return jsonable(obj.item(), where)
  if isinstance(obj, (np.ndarray, jax.Array)):
    return jsonable(np.asarray(obj).tolist(), where)
  if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
    return {
      f.name: jsonable(getattr(obj, f.name), f"{where}.{f.name}") for f in dataclasses.fields(obj)
    }
  if isinstance(obj, Mapping):
    out = {}
    for key, value in obj.items():
      if not isinstance(key, str):
        raise ValueError(
          f"{where} has a key {key!r} of type {type(key).__name__}; JSON keys must be str"
        )
      out[key] = jsonable(value, f"{where}.{key}")
    return out
  if isinstance(obj, (list, tuple)):
    return [jsonable(v, f"{where}[{i}]") for i, v in enumerate(obj)]
  if isinstance(obj, os.PathLike):
    return os.fspath(obj)
  raise ValueError(
    f"{where} holds a {type(obj).__name__} ({str(obj)[:80]!r}); allowed in JSON: dict with "
    "str keys, list/tuple, str, int, float, bool, None, numpy scalars/arrays, dataclasses, "
    "paths"
  )


def fsync_dir(path: os.PathLike | str) -> None:
  """Flushes a folder's entries (a rename into it); silently skipped where refused."""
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


def fsync_tree(root: pathlib.Path) -> None:
  """Flushes every file and folder under ``root`` (and ``root``'s entry in its parent)."""
  for dirpath, _, filenames in os.walk(root):
    for name in filenames:
      _fsync_file(os.path.join(dirpath, name))
    fsync_dir(dirpath)
  fsync_dir(root.parent)


def _fsync_file(path: os.PathLike | str) -> None:
  fd = os.open(path, os.O_RDONLY)
  try:
    os.fsync(fd)
  finally:
    os.close(fd)


# The permissions of every file a run writes, before the umask (what open() gives).
FILE_MODE = 0o666


@contextlib.contextmanager
def atomic_path(path: os.PathLike | str, *, mode: int | None = None) -> Iterator[str]:
  """Yields a temporary path next to ``path``; on success moves it over ``path``, durably.

  The body writes the complete file at the yielded path (and closes it). On a normal exit the
  file is fsynced, moved over ``path`` with ``os.replace`` and the folder fsynced; if the body
  (or any of that) raises, the temporary file is removed and ``path`` is untouched. The folder
  must exist.

  Args:
    path: the destination file.
    mode: if given, the file's permissions become ``mode & ~umask`` before the rename (the
      temporary file is created ``0600``); None keeps ``0600``.

  Yields:
    The temporary file's path (a str), ``<folder>/.<name>.<random>.tmp``.
  """
  path = os.fspath(path)
  folder = os.path.dirname(os.path.abspath(path))
  fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=folder)
  os.close(fd)
  try:
    yield tmp
    _fsync_file(tmp)
    if mode is not None:
      umask = os.umask(0)
      os.umask(umask)
      os.chmod(tmp, mode & ~umask)
    os.replace(tmp, path)
  except BaseException as e:
    if os.path.exists(tmp):
      os.unlink(tmp)
    if isinstance(e, OSError) and e.errno is not None and e.filename in (None, tmp):
      e.filename = path  # name the file being written, not its temporary twin
    raise
  fsync_dir(folder)  # make the rename itself durable


def write_json_atomic(path: os.PathLike | str, obj: Any, *, indent: int | None = 2) -> pathlib.Path:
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
  data = json.dumps(jsonable(obj, path.name), indent=indent, sort_keys=False) + "\n"
  return write_text_atomic(path, data)


def write_text_atomic(path: os.PathLike | str, text: str) -> pathlib.Path:
  """Writes ``text`` (UTF-8) to ``path`` atomically: temp file, fsync, ``os.replace``.

  Readers see either the old file or the complete new one, never a partial write. The parent
  folder is created if needed and fsynced after the rename. The file gets the usual
  permissions (``0666`` less the umask), as every file of a run does. Returns the destination
  path.
  """
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  with atomic_path(path, mode=FILE_MODE) as tmp:
    with open(tmp, "w", encoding="utf-8") as f:
      f.write(text)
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


# errno of the write failures a run reports as one line (cfjax.errors.WriteError).
WRITE_ERRNOS = {
  errno.ENOSPC: "no space left on the device",
  errno.EDQUOT: "the disk quota is exceeded",
  errno.EACCES: "permission denied",
  errno.EPERM: "permission denied",
  errno.EROFS: "the file system is read-only",
}
# How the same failures read inside the messages of libraries that wrap them (TensorStore's,
# under Orbax: "... No space left on device [os_error_code='28']").
_WRITE_TEXTS = {
  "No space left on device": errno.ENOSPC,
  "Disk quota exceeded": errno.EDQUOT,
  "Permission denied": errno.EACCES,
  "Read-only file system": errno.EROFS,
}


def write_failure(error: BaseException) -> str | None:
  """What kind of write failure ``error`` is (``"no space left on the device"``, ...), or None
  when it is not one (an ``OSError`` by its errno, another error by its message)."""
  if isinstance(error, OSError) and error.errno in WRITE_ERRNOS:
    return WRITE_ERRNOS[error.errno]
  text = str(error)
  for needle, number in _WRITE_TEXTS.items():
    if needle in text:
      return WRITE_ERRNOS[number]
  return None
