"""Run logging: one readable console line per log interval, JSONL, TensorBoard, progress bars.

``RunLogger(run_dir)`` writes ``metrics.jsonl`` (one JSON object per call of :meth:`scalars`,
with ``stage``, ``step`` and wall ``time``) and TensorBoard events under ``tb/`` (tensorboardX),
and prints through ``tqdm.write`` so lines do not tear the progress bars.
"""

from __future__ import annotations

import contextlib
import json
import math
import pathlib
import sys
import time
from typing import Iterable, Mapping

import tqdm
from tensorboardX import SummaryWriter

from cfjax import fileio
from cfjax import run_folder


class RunLogger:
  """Console + JSONL + TensorBoard logger of one run (a context manager)."""

  def __init__(self, run_dir: pathlib.Path | str, *, stream=None, write_files: bool = True):
    """``write_files=False`` (the non-zero processes of a multi-process run) prints only."""
    self.run_dir = pathlib.Path(run_dir)
    self._jsonl = self._tb = None
    if write_files:
      self.run_dir.mkdir(parents=True, exist_ok=True)
      self._jsonl = open(run_folder.RunFolder(self.run_dir).metrics, "a", encoding="utf-8")
      self._tb = SummaryWriter(str(run_folder.RunFolder(self.run_dir).tensorboard))
    self._stream = stream if stream is not None else sys.stdout
    self._start = time.time()

  def __enter__(self) -> "RunLogger":
    return self

  def __exit__(self, *exc) -> None:
    self.close()

  def close(self) -> None:
    """Closes the files. A file that cannot be flushed (a full disk) is closed without it:
    the error that stops the run is reported once, by whoever hit it first; metrics.jsonl
    keeps every line written before."""
    if self._jsonl is None:
      return
    jsonl, tb, self._jsonl, self._tb = self._jsonl, self._tb, None, None
    try:
      jsonl.close()
    except OSError:
      pass
    try:
      tb.close()
    except OSError:
      _abandon(tb)

  def drop(self, stage: str, after_step: int = -1) -> int:
    """Removes the metrics.jsonl records of ``stage`` with ``step > after_step`` (all of the
    stage's records by default) and returns how many. A resumed stage calls it for the steps
    it will log again, so a reader never sees two values for one (stage, step); TensorBoard
    keeps its own event files (it shows the newest value of a step)."""
    if self._jsonl is None:
      return 0
    self._jsonl.close()
    path = run_folder.RunFolder(self.run_dir).metrics
    kept, dropped = [], 0
    for line in path.read_text(encoding="utf-8").splitlines():
      try:
        record = json.loads(line)
      except json.JSONDecodeError:
        dropped += 1  # a line torn by a kill
        continue
      if record.get("stage") == stage and int(record.get("step", 0)) > after_step:
        dropped += 1
      else:
        kept.append(line)
    if dropped:
      fileio.write_text_atomic(path, "".join(line + "\n" for line in kept))
    self._jsonl = open(path, "a", encoding="utf-8")  # noqa: SIM115
    return dropped

  def info(self, text: str) -> None:
    tqdm.tqdm.write(f"[{time.time() - self._start:7.1f}s] {text}", file=self._stream)

  def scalars(
    self,
    stage: str,
    step: int,
    metrics: Mapping[str, float],
    line_keys: Iterable[str] | None = None,
  ) -> None:
    """Logs ``metrics`` of ``stage`` at ``step``; prints ``line_keys`` (all if None) on one line."""
    record = {"stage": stage, "step": int(step), "time": round(time.time() - self._start, 3)}
    record.update({k: float(v) for k, v in metrics.items()})
    if self._jsonl is not None:
      self._jsonl.write(json.dumps(record) + "\n")
      self._jsonl.flush()
      for k, v in metrics.items():
        if math.isfinite(float(v)):
          self._tb.add_scalar(f"{stage}/{k}", float(v), int(step))
    keys = list(metrics) if line_keys is None else [k for k in line_keys if k in metrics]
    shown = "  ".join(f"{k}={_fmt(metrics[k])}" for k in keys)
    self.info(f"{stage} step {step}: {shown}")

  @contextlib.contextmanager
  def progress(self, stage: str, total: int, initial: int = 0):
    """A tqdm bar with ETA for one stage."""
    bar = tqdm.tqdm(
      total=total,
      initial=initial,
      desc=stage,
      file=self._stream,
      dynamic_ncols=True,
      leave=True,
      mininterval=1.0,
    )
    try:
      yield bar
    finally:
      bar.close()


def _fmt(value: float) -> str:
  value = float(value)
  if value != 0 and (abs(value) >= 1e4 or abs(value) < 1e-3):
    return f"{value:.3e}"
  return f"{value:.4f}"


def _abandon(writer) -> None:
  """Marks a tensorboardX writer whose flush failed as closed, so that its exit hook does not
  flush (and fail) again; its worker thread is a daemon and ends with the process."""
  for file_writer in getattr(writer, "all_writers", {}).values():
    event_writer = getattr(file_writer, "event_writer", None)
    if event_writer is not None:
      event_writer._closed = True  # pylint: disable=protected-access
