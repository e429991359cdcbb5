"""What every table of ``experiments.paper`` shares: the context, the runs (trained as
``python -m cfjax.train`` processes, or reused), the cached evaluations, aggregation over seeds
and the Markdown output."""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
from typing import Any

import numpy as np

from experiments import common


TABLES = (
  "main",
  "stabilizers",
  "jitter",
  "filters",
  "hyper",
  "history",
  "rl",
  "factorial",
  "spectrum",
  "pareto",
  "seam_theory",
  "latency",
)
EVAL_ONLY = ("main", "stabilizers", "jitter", "filters")
# Columns of every table (result keys of cfjax.evaluation), in the paper's order.
COLUMNS = ("success", "msd1", "msd2", "msd3", "bjump", "bratio", "hf_ratio", "tv_l1", "arl")


# A variant is {name: config overrides} (TrainConfig fields); {} is the base run.
Variants = dict[str, dict[str, Any]]


def _as_flags(overrides: dict[str, Any]) -> list[str]:
  """``overrides`` as ``cfjax.train`` flags (for the runs started as processes)."""
  from cfjax import flags  # pylint: disable=import-outside-toplevel

  return flags.as_flags(overrides)


# ----------------------------------------------------------------------------------------------
# Runs.


def _folder(run_dir: pathlib.Path):
  """``cfjax.run_folder.RunFolder(run_dir)`` (imported here: ``--help`` answers without jax)."""
  from cfjax import run_folder  # pylint: disable=import-outside-toplevel

  return run_folder.RunFolder(run_dir)


def _file_name(name: str) -> str:
  from cfjax import run_folder  # pylint: disable=import-outside-toplevel

  return run_folder.file_name(name)


@dataclasses.dataclass
class Ctx:
  """What every table needs: the arguments, the base flags and where the runs live."""

  args: argparse.Namespace
  out: pathlib.Path
  seeds: list[int]
  flags: list[str]

  restored: dict = dataclasses.field(default_factory=dict)

  def base_dir(self, seed: int) -> pathlib.Path:
    return self.out / "base" / f"s{seed}"

  def restore(self, run_dir: pathlib.Path, stage: str | None = None):
    """``finished_runs.restore_finished(run_dir, stage)``, once per process: the env (and with it
    every compiled env step) is shared by all the evaluations of a table. ``stage`` defaults
    to the run's final policy (``awac_final``; ``bc_final`` for a run with ``--awac-iters=0``,
    whose final policy is the BC one)."""
    from cfjax import finished_runs  # pylint: disable=import-outside-toplevel

    if stage is None:
      stage = finished_runs.final_stage(_run_config(run_dir))
    key = (str(run_dir), stage)
    if key not in self.restored:
      self.restored[key] = finished_runs.restore_finished(run_dir, stage)
    return self.restored[key]


def _base_demos(ctx: Ctx):
  """``seed_flags`` for a variant's new run: the base run's demonstrations of that seed
  (``--demos``). The expert's episodes depend only on the env, the seed and ``--num-demos``,
  which no variant changes, so they equal the ones the run would collect; sharing them saves
  each variant the demos stage. A run folder that already holds a config resumes as it was."""

  def flags(seed: int, folder: pathlib.Path) -> list[str]:
    demos = _folder(ctx.base_dir(seed)).demos
    if _folder(folder).has_run or not demos.is_file():
      return []
    return [f"--demos={demos.absolute()}"]

  return flags


def run_groups(ctx: Ctx, groups: list[tuple[str, Variants]]) -> None:
  """Runs (or resumes) in one pool of ``--jobs`` processes every unfinished run of ``groups``
  (``[(group, variants)]``): each seed's base run first, then each group's variants in the
  given order, seed by seed. A variant started once its seed's base run has demonstrations
  reuses them (:func:`_base_demos`). Raises naming the runs that failed."""
  from experiments import seeds as seeds_lib  # pylint: disable=import-outside-toplevel

  queue = [("base", s, []) for s in ctx.seeds]
  for group, variants in groups:
    queue += [
      (f"{group}/{_file_name(name)}", s, _as_flags(flags))
      for s in ctx.seeds
      for name, flags in variants.items()
      if flags
    ]
  queue = list({(name, s): (name, s, f) for name, s, f in queue}.values())
  codes = seeds_lib.run_queue(
    ctx.out, queue, ctx.flags, ctx.args.jobs, ctx.args.cores_per_job, _base_demos(ctx)
  )
  failed = {f"{name} s{s}": c for (name, s), c in codes.items() if c}
  if failed:
    raise RuntimeError(f"runs failed {failed}; their logs are in {ctx.out}")


def train_runs(ctx: Ctx, group: str, variants: Variants) -> dict[str, dict]:
  """Runs (or resumes) ``python -m cfjax.train`` for every (variant, seed) not finished
  (:func:`run_groups`); returns ``{variant: {seed: run folder}}`` (a variant with no flags is
  the base run)."""
  run_groups(ctx, [(group, variants)])
  return {
    name: {
      s: (ctx.base_dir(s) if not flags else ctx.out / group / _file_name(name) / f"s{s}")
      for s in ctx.seeds
    }
    for name, flags in variants.items()
  }


def _results(run_dir: pathlib.Path) -> dict:
  return json.loads(_folder(run_dir).results.read_text(encoding="utf-8"))


def _cached_eval(run_dir: pathlib.Path, key: str, compute) -> dict:
  """``compute()`` once per run folder and key (kept in ``RunFolder.cache(key)``)."""
  from cfjax import fileio  # pylint: disable=import-outside-toplevel

  path = _folder(run_dir).cache(key)
  if path.is_file():
    return json.loads(path.read_text(encoding="utf-8"))
  value = compute()
  fileio.write_json_atomic(path, value)
  return value


def _jsonable_row(row: dict) -> dict:
  return {k: float(v) for k, v in row.items() if np.isscalar(v)}


def _eval_key(executor, jitter, num_envs: int) -> str:
  return json.dumps(
    {"executor": executor.config(), "jitter_ms": float(jitter or 0.0), "episodes": num_envs},
    sort_keys=True,
  )


def _run_config(run_dir: pathlib.Path):
  """The stored config of a run folder (:func:`experiments.common.run_config`)."""
  return common.run_config(run_dir)


def evaluate_executors(ctx: Ctx, seed: int, make_executors, jitter=None, run_dir=None) -> dict:
  """``{row: metrics}`` of seed's base run (or ``run_dir``; its final policy) under
  ``make_executors(config)`` (``{row: Executor}``) on the run's held-out resets. Each
  (executor, jitter, episodes) is evaluated once per run folder (``RunFolder.cache("evals")``,
  first filled from the run's own evaluation in results.json: same checkpoint, resets and
  code path), so the tables share their rows."""
  from cfjax import config as config_lib  # pylint: disable=import-outside-toplevel
  from cfjax import executors as executors_lib  # pylint: disable=import-outside-toplevel
  from cfjax import fileio, finished_runs, pipeline  # pylint: disable=import-outside-toplevel

  run_dir = ctx.base_dir(seed) if run_dir is None else run_dir
  config = _run_config(run_dir)
  num_envs = ctx.args.eval_envs or config.eval_envs
  path = _folder(run_dir).cache("evals")
  cache = json.loads(path.read_text(encoding="utf-8")) if path.is_file() else {}
  if not cache:
    stored = _results(run_dir)["final"]
    for name, ex in executors_lib.build(config).items():
      if name in stored:
        cache[_eval_key(ex, config.eval_jitter, config.eval_envs)] = _jsonable_row(stored[name])
  executors = make_executors(config)
  keys = {name: _eval_key(ex, jitter, num_envs) for name, ex in executors.items()}
  todo = {name: ex for name, ex in executors.items() if keys[name] not in cache}
  if todo:
    config, env, _, policy, _, params = ctx.restore(run_dir)
    stage = finished_runs.final_stage(config)
    weak = finished_runs.contrast_params(run_dir, stage, todo)  # BID's forward contrast, if any
    plan = config_lib.plan(config).eval.replace(executors=todo, num_envs=num_envs)
    result = pipeline.evaluate_run(
      plan, env, policy, params, jitter=jitter, measure_arl=True, weak_params=weak
    )
    for name in todo:
      cache[keys[name]] = _jsonable_row(result.table[name])
    fileio.write_json_atomic(path, cache)
  return {name: cache[keys[name]] for name in executors}


# ----------------------------------------------------------------------------------------------
# Aggregation and Markdown.


def aggregate(per_seed: dict[int, dict[str, dict]]) -> dict[str, dict[str, dict]]:
  """``{row: {metric: summary over seeds (+ per_seed)}}`` from ``{seed: {row: metrics}}``."""
  rows: dict[str, dict[str, dict]] = {}
  for seed, table in per_seed.items():
    for row, metrics in table.items():
      for key, value in metrics.items():
        rows.setdefault(row, {}).setdefault(key, {})[seed] = float(value)
  return {
    row: {key: {**common.summary(list(v.values())), "per_seed": v} for key, v in metrics.items()}
    for row, metrics in rows.items()
  }


def paired_effects(agg: dict, pairs: dict[str, tuple[str, str]], metrics) -> dict:
  """``{label: {metric: difference}}``: for each ``label: (first row, second row)`` of
  :func:`aggregate`'s table, the paired difference over seeds first - second of each
  ``(metric, sense)`` both rows have (:func:`experiments.common.paired_difference`; sense +1:
  higher is better, -1: lower)."""
  return {
    label: {
      m: common.paired_difference(agg[a][m]["per_seed"], agg[b][m]["per_seed"], sense)
      for m, sense in metrics
      if m in agg[a] and m in agg[b]
    }
    for label, (a, b) in pairs.items()
  }


def effects_markdown(effects: dict, first: str, metrics) -> str:
  """:func:`paired_effects`'s table as Markdown: each cell ``diff ± CI``, the better side, and
  (where the interval holds 0) the paired seeds that would resolve the measured mean
  difference; ``metrics``: ``(metric, sense)`` pairs, the columns."""
  names = [m for m, _ in metrics]
  lines = [f"| {first} | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
  for row, by_metric in effects.items():
    cells = []
    for m in names:
      d = by_metric.get(m)
      if d is None:
        cells.append("n/a")
        continue
      cell = f"{d['diff_mean']:+.3g} ± {d['diff_ci95']:.2g} ({d['better']}"
      if d["better"] == "no clear difference":
        n = d["seeds_to_resolve"]
        cell += f"; ~{n:.0f} seeds" if n != float("inf") else "; no difference measured"
      cells.append(cell + ")")
    lines.append(f"| {row} | " + " | ".join(cells) + " |")
  return "\n".join(lines)


def markdown_table(table: dict, columns=None, first: str = "row") -> str:
  """``aggregate``'s table as Markdown: mean ± 95% CI per cell (``cfjax.tables``). Default
  columns: :data:`COLUMNS`, with a chained env's Avg. Len and at-least-k rates (CALVIN's
  columns) in place of Success."""
  from cfjax import tables  # pylint: disable=import-outside-toplevel

  if columns is None:
    keys = {k for metrics in table.values() for k in metrics}
    chain = ["avg_len"] + sorted(k for k in keys if k.startswith("len>="))
    columns = (tuple(chain) + COLUMNS[1:]) if "avg_len" in keys else COLUMNS

  means = {row: {k: v["mean"] for k, v in m.items()} for row, m in table.items()}
  ci95 = {row: {k: v["ci95"] for k, v in m.items()} for row, m in table.items()}
  return tables.to_markdown(means, spread=ci95, columns=columns, first=first)


def footer(ctx: Ctx, table: str) -> list[str]:
  from cfjax import provenance  # pylint: disable=import-outside-toplevel

  n = len(ctx.seeds)
  return [
    "",
    f"Each cell: mean ± 95% CI over {n} seed(s) {ctx.seeds} (Student t; one seed: the mean "
    "alone); each seed's value is the mean over its held-out episodes."
    + (
      " **--quick: the quick preset's sizes, the numbers mean nothing.**" if ctx.args.quick else ""
    ),
    "",
    f"Command: `{common.command_line('experiments.paper', ctx.args.argv)}`",
    "",
    provenance.markdown(provenance.describe()),
    "",
  ]


def _write(ctx: Ctx, table: str, title: str, body: list[str], payload: dict) -> pathlib.Path:
  text = "\n".join([f"# {title}", "", *body, *footer(ctx, table)])
  print(text)
  return common.write_outputs(
    ctx.out / table, {"table": table, "seeds": ctx.seeds, "quick": ctx.args.quick, **payload}, text
  )


# ----------------------------------------------------------------------------------------------
# Rows of the tables.


def _factor(variant: str, flags: dict[str, Any]) -> str:
  """The factor a variant changes: the name before ``=`` where that is one word (``"L=8
  (O=6)"`` -> ``"L"``), else the config fields it sets (``"AWAC w/o KL"`` -> ``"beta_kl"``)."""
  head = variant.split("=")[0]
  return head if head.isidentifier() else ",".join(flags)


def _variants(ctx: Ctx, variants: Variants) -> Variants:
  """The rows to run: the default (no flags) and, with ``--factors``, only those factors' rows;
  ``--quick``: the first two."""
  if ctx.args.factors:
    keep = set(ctx.args.factors.split(","))
    variants = {k: v for k, v in variants.items() if not v or _factor(k, v) in keep}
  if not ctx.args.quick:
    return variants
  return dict(list(variants.items())[:2])


def _final_rows(runs: dict[str, dict[int, pathlib.Path]], row: str = "chunkflow") -> dict:
  return {
    seed: {
      name: _jsonable_row(_results(by_seed[seed])["final"][row]) for name, by_seed in runs.items()
    }
    for seed in next(iter(runs.values()))
  }


def _paths(runs):
  return {name: {str(s): str(p) for s, p in by_seed.items()} for name, by_seed in runs.items()}
