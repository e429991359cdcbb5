"""cfjax.run_folder: the named paths of a run folder."""

from __future__ import annotations

import os
import pathlib

from cfjax import run_folder


def test_paths_are_absolute_and_named(tmp_path, monkeypatch):
  monkeypatch.chdir(tmp_path)
  folder = run_folder.RunFolder("runs/x")
  assert folder.root == tmp_path / "runs" / "x" and folder.root.is_absolute()
  os.chdir("/")  # a later chdir does not move the run
  assert folder.config == tmp_path / "runs" / "x" / "config.json"
  assert folder.checkpoints.name == "checkpoints" and folder.lock.name == ".lock"
  assert not folder.has_run and not folder.is_finished
  folder.root.mkdir(parents=True)
  folder.config.write_text("{}")
  folder.results.write_text("{}")
  assert folder.has_run and folder.is_finished
  assert run_folder.RunFolder(pathlib.Path("~")).root == pathlib.Path.home()


def test_cache_names_are_file_names():
  folder = run_folder.RunFolder("/r")
  assert folder.cache("filters-offline") == pathlib.Path("/r/paper-filters-offline.json")
  assert run_folder.file_name("AWAC w/o continuity + seam") == "AWAC_w_o_continuity___seam"
  assert run_folder.file_name("lambda_b=0.1") == "lambda_b-0.1"


def test_layout_text_lists_every_entry():
  text = run_folder.layout_text()
  assert all(name in text for name, _ in run_folder.LAYOUT)
