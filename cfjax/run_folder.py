"""The run folder: every file a run (``python -m cfjax.train``) and the experiments that read
it keep there, by name. Nothing else spells a path inside a run folder.

The layout is :data:`LAYOUT` (``python -m cfjax.train --help`` prints it).
"""

from __future__ import annotations

import dataclasses
import pathlib

LAYOUT = (
  ("config.json", "the resolved config (rebuilds everything; read back by --resume)"),
  ("provenance.json", "one record per start or resume (commit, versions, machine)"),
  ("demos.hdf5", "the demonstrations used (cfjax.data format)"),
  ("checkpoints/", "orbax checkpoints per stage (cfjax.checkpoint)"),
  ("metrics.jsonl", "one JSON object per log interval and per evaluation"),
  ("tb/", "TensorBoard event files"),
  ("results.json", "the final evaluation per executor (+ the BC-only rows, stage times)"),
  ("report.md", "the results table, with the figures below"),
  ("psd.png, trace.png", "the paper's spectrum and teaser figures on this run"),
  ("videos/", "rendered evaluation episodes (--video)"),
  (".lock", "held while a process runs in the folder"),
  ("paper-<key>.json", "caches of experiments.paper's evaluations of this run"),
)


@dataclasses.dataclass(frozen=True)
class RunFolder:
  """The named paths of one run folder (nothing is created or read by building one).

  Attributes:
    root: the folder, made absolute (Orbax refuses relative checkpoint paths, and a later
      ``chdir`` must not move the run).
  """

  root: pathlib.Path

  def __post_init__(self):
    object.__setattr__(self, "root", pathlib.Path(self.root).expanduser().absolute())

  @property
  def config(self) -> pathlib.Path:
    return self.root / "config.json"

  @property
  def provenance(self) -> pathlib.Path:
    return self.root / "provenance.json"

  @property
  def demos(self) -> pathlib.Path:
    return self.root / "demos.hdf5"

  @property
  def checkpoints(self) -> pathlib.Path:
    return self.root / "checkpoints"

  @property
  def metrics(self) -> pathlib.Path:
    return self.root / "metrics.jsonl"

  @property
  def tensorboard(self) -> pathlib.Path:
    return self.root / "tb"

  @property
  def results(self) -> pathlib.Path:
    return self.root / "results.json"

  @property
  def report(self) -> pathlib.Path:
    return self.root / "report.md"

  @property
  def psd(self) -> pathlib.Path:
    return self.root / "psd.png"

  @property
  def trace(self) -> pathlib.Path:
    return self.root / "trace.png"

  @property
  def videos(self) -> pathlib.Path:
    return self.root / "videos"

  @property
  def lock(self) -> pathlib.Path:
    return self.root / ".lock"

  def cache(self, key: str) -> pathlib.Path:
    """Where ``experiments.paper`` keeps its evaluation ``key`` of this run
    (``paper-<key>.json``, the key made a file name)."""
    return self.root / f"paper-{file_name(key)}.json"

  @property
  def has_run(self) -> bool:
    """Whether a run was started here (its config.json exists)."""
    return self.config.is_file()

  @property
  def is_finished(self) -> bool:
    """Whether the run finished (its results.json exists)."""
    return self.results.is_file()


def file_name(text: str) -> str:
  """``text`` (a variant's name, a cache key) as a file or folder name: letters, digits,
  ``-``, ``_`` and ``.`` kept, ``=`` made ``-``, any other character ``_``."""
  keep = "".join(ch if ch.isalnum() or ch in "-_.=" else "_" for ch in text)
  return keep.replace("=", "-")


def layout_text() -> str:
  """The layout as the aligned two-column text of the CLI's and this module's docstring."""
  width = max(len(name) for name, _ in LAYOUT) + 1
  return "\n".join(f"  {name.ljust(width)}{what}" for name, what in LAYOUT)
