"""Tests for cfjax.fileio: atomic writes and the JSON helpers."""

import json
import os
import pathlib
import re
import stat

import cfjax  # noqa: F401  (XLA flags before jax)
from cfjax import fileio
from cfjax.chunking import ChunkSpec

import numpy as np
import pytest


def test_write_json_atomic(tmp_path):
  path = tmp_path / "sub" / "config.json"
  obj = {
    "env": "arm_insert",
    "spec": ChunkSpec(10, 8, 1),
    "sizes": (64, 64),
    "lr": np.float32(0.5),
    "out": pathlib.Path("/x/y"),
  }
  assert fileio.write_json_atomic(path, obj) == path
  assert fileio.read_json(path) == {
    "env": "arm_insert",
    "spec": {"L": 10, "O": 8, "d": 1},
    "sizes": [64, 64],
    "lr": 0.5,
    "out": "/x/y",
  }
  fileio.write_json_atomic(path, {"v": 2})
  assert json.loads(path.read_text()) == {"v": 2}
  # A value that is not JSON-able fails before anything is written: the old file survives.
  with pytest.raises(ValueError, match=r"config.json.fn holds a function"):
    fileio.write_json_atomic(path, {"fn": lambda x: x})
  assert fileio.read_json(path) == {"v": 2}
  assert sorted(os.listdir(path.parent)) == ["config.json"]  # no temp files left
  # An interrupted replace leaves the old file and no temp file.
  original_replace = os.replace

  def failing_replace(src, dst):
    raise OSError("disk full")

  os.replace = failing_replace
  try:
    with pytest.raises(OSError, match="disk full"):
      fileio.write_json_atomic(path, {"v": 3})
  finally:
    os.replace = original_replace
  assert fileio.read_json(path) == {"v": 2}
  assert sorted(os.listdir(path.parent)) == ["config.json"]
  path.write_text("{not json")
  with pytest.raises(ValueError, match=re.escape(f"{path} is not valid JSON")):
    fileio.read_json(path)


@pytest.mark.parametrize("mode", [None, 0o666])
def test_atomic_path_replaces_on_success_and_cleans_up_on_failure(tmp_path, mode):
  path = tmp_path / "f.bin"
  path.write_bytes(b"old")
  with pytest.raises(RuntimeError, match="boom"):
    with fileio.atomic_path(path, mode=mode) as tmp:
      assert os.path.dirname(tmp) == str(tmp_path)
      with open(tmp, "wb") as f:
        f.write(b"half")
      raise RuntimeError("boom")
  assert path.read_bytes() == b"old"
  assert os.listdir(tmp_path) == ["f.bin"]
  with fileio.atomic_path(path, mode=mode) as tmp:
    with open(tmp, "wb") as f:
      f.write(b"new")
  assert path.read_bytes() == b"new"
  assert os.listdir(tmp_path) == ["f.bin"]
  umask = os.umask(0)
  os.umask(umask)
  want = 0o600 if mode is None else mode & ~umask  # mkstemp's 0600 unless a mode is given
  assert stat.S_IMODE(path.stat().st_mode) == want
