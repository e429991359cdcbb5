"""How a stage reports: one interval's metrics to the console, metrics.jsonl and TensorBoard
(:class:`cfjax.logging_utils.RunLogger`) and to the caller's ``progress_fn``; an evaluation as
one flat record; a progress bar. Every function takes ``log=None`` (nothing logged).
"""

from __future__ import annotations

import contextlib
from typing import Callable, Mapping

import numpy as np

from cfjax import evaluation
from cfjax.logging_utils import RunLogger


# progress_fn(stage, step, metrics): what every stage reports after each logged interval.
ProgressFn = Callable[[str, int, Mapping[str, float]], None]


def report(
  log: RunLogger | None,
  progress_fn: ProgressFn | None,
  stage: str,
  step: int,
  metrics: Mapping[str, float],
  line_keys=None,
) -> None:
  """Logs one interval's ``metrics`` (console, metrics.jsonl, TensorBoard) and calls
  ``progress_fn`` with them."""
  if log is not None:
    log.scalars(stage, step, metrics, line_keys=line_keys)
  if progress_fn is not None:
    progress_fn(stage, int(step), dict(metrics))


def info(log: RunLogger | None, text: str) -> None:
  if log is not None:
    log.info(text)


def progress_bar(log: RunLogger | None, stage: str, total: int, initial: int):
  return (
    log.progress(stage, total=total, initial=initial)
    if log is not None
    else (contextlib.nullcontext(_NoBar()))
  )


class _NoBar:
  def update(self, n: int) -> None:  # pylint: disable=unused-argument
    return None


def report_eval(log, progress_fn, stage: str, result: evaluation.EvalResult) -> None:
  """One ``stage`` record of an evaluation (replacing an earlier one) and its progress call."""
  if log is not None:
    log.drop(stage)  # one evaluation record per run, the newest
  report(
    log,
    progress_fn,
    stage,
    0,
    flat_eval_record(result),
    [f"{name}/success" for name in result.table],
  )


def flat_eval_record(result: evaluation.EvalResult) -> dict:
  """One flat metrics.jsonl record of an evaluation: ``<executor>/<metric>`` (the mean),
  ``<executor>/<metric>/sem``, ``<executor>/<metric>/ci95`` (half-width) and
  ``<executor>/<metric>/n`` (episodes where the value is defined)."""
  out = {}
  for name, row in result.table.items():
    for metric, value in row.items():
      if not np.isscalar(value):
        continue
      out[f"{name}/{metric}"] = float(value)
      for part, source in (("sem", result.spread), ("ci95", result.ci95), ("n", result.counts)):
        if metric in source.get(name, {}):
          out[f"{name}/{metric}/{part}"] = float(source[name][metric])
  return out
