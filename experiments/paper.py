"""The ChunkFlow paper's tables and figures, each as one command over cfjax's envs.

  python -m experiments.paper TABLE [--env arm_insert] [--seeds 0,1,2] [--preset cpu|gpu]
      [--quick] [--out DIR] [--jobs N] [--eval-envs N]

TABLE is one of :data:`TABLES` (after the paper's labels):

* ``main`` (tab:main_results), ``stabilizers`` (tab:abl_infer_stab A1/A2), ``jitter``
  (tab:abl_infer_stab B) and ``filters`` (tab:ablation_filter_main) evaluate the ``awac_final``
  checkpoints of the base runs ``DIR/base/s<seed>`` (one ``python -m cfjax.train`` run per
  seed, trained first if missing) under other executors: no retraining.
* ``hyper`` (tab:ablation_hyper), ``history`` (tab:ablation_historylen) retrain one variant
  per row (``DIR/<table>/<variant>/s<seed>``, whole pipeline runs); ``rl``
  (tab:ablation_rl_merged) fine-tunes each seed's BC checkpoint of the base run again per
  variant (``DIR/rl/<variant>/s<seed>``).
* ``spectrum`` (fig:hf_plot), ``pareto`` (fig:pareto) and ``seam_theory`` are read from the
  ``hyper`` runs (trained first if missing).

Every run is a folder: a finished one is reused, a killed one resumed, so a killed table
continues where it stopped. Every cell is mean ± 95% CI over seeds (Student t); the command,
machine and versions are printed under each table. ``--quick`` shrinks everything to the
``quick`` preset (tiny networks, a few episodes, the first variants of each table, seed 0 unless
``--seeds`` says otherwise) to check the path end to end; its numbers mean nothing. Writes
``DIR/TABLE.md``, ``DIR/TABLE.json`` (and PNGs).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib
import sys
import time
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
  "spectrum",
  "pareto",
  "seam_theory",
)
EVAL_ONLY = ("main", "stabilizers", "jitter", "filters")
# Columns of every table (result keys of cfjax.evaluation), in the paper's order.
COLUMNS = ("success", "msd1", "msd2", "msd3", "bjump", "bratio", "hf_ratio", "tv_l1", "arl")


# ----------------------------------------------------------------------------------------------
# The variants of each table.


# A variant is {name: config overrides} (TrainConfig fields); {} is the base run.
Variants = dict[str, dict[str, Any]]


def _hyper_variants() -> Variants:
  """One factor at a time from the defaults. The paper's own L = 8, O = 8 row has S = 0 (no
  valid geometry): L = 8 runs with O = 6 (S = 2)."""
  out: Variants = {"default": {}}
  for name, values in (
    ("lambda_tv", ("0.008", "0.015")),
    ("lambda_d2", ("0.003", "0.007")),
    ("lambda_b", ("0.02", "0.04")),
    ("lambda_prior", ("1e-4", "3e-4")),
  ):
    for v in values:
      out[f"{name}={v}"] = {name: float(v)}
  for o in (0, 2, 4):
    out[f"O={o}"] = {"overlap": o}
  out["L=8 (O=6)"] = {"chunk_len": 8, "overlap": 6}
  out["L=12"] = {"chunk_len": 12}
  return out


def _history_variants() -> Variants:
  """p in {0, 2, 4, 8}, each with and without history corruption and scheduled sampling."""
  out: Variants = {}
  for p in (0, 2, 4, 8):
    on = {} if p == 0 else {"history_len": p}
    out[f"p={p}"] = on
    if p > 0:
      out[f"p={p}, no corruption/SS"] = {
        **on,
        "hist_drop": 0.0,
        "hist_noise": 0.0,
        "alpha_max": 0.0,
      }
  return out


RL_VARIANTS: Variants = {
  "AWAC (ours)": {},
  "AWAC w/o continuity & seam": {"awac_smoothness": False},
  "AWAC w/o KL": {"beta_kl": 0.0},
  "AWAC + entropy (λ_H = 0.01)": {"lambda_h": 0.01},
  "AWAC, w_max = 5": {"w_max": 5.0},
  "AWAC, w_max = 100": {"w_max": 100.0},
}


def _as_flags(overrides: dict[str, Any]) -> list[str]:
  """``overrides`` as ``cfjax.train`` flags (for the runs started as processes)."""
  from cfjax import flags  # pylint: disable=import-outside-toplevel

  return flags.as_flags(overrides)


TRAINED = {"hyper": _hyper_variants, "history": _history_variants}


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
    """``pipeline.restore_finished(run_dir, stage)``, once per process: the env (and with it
    every compiled env step) is shared by all the evaluations of a table. ``stage`` defaults
    to the run's final policy (``awac_final``; ``bc_final`` for a run with ``--awac-iters=0``,
    whose final policy is the BC one)."""
    from cfjax import pipeline  # pylint: disable=import-outside-toplevel

    if stage is None:
      stage = "awac_final" if _run_config(run_dir).awac_iters > 0 else "bc_final"
    key = (str(run_dir), stage)
    if key not in self.restored:
      self.restored[key] = pipeline.restore_finished(run_dir, stage)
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


def train_runs(ctx: Ctx, group: str, variants: Variants) -> dict[str, dict]:
  """Runs (or resumes) ``python -m cfjax.train`` for every (variant, seed) not finished;
  returns ``{variant: {seed: run folder}}`` (a variant with no flags is the base run, which
  runs first; the others reuse its demonstrations, :func:`_base_demos`)."""
  from experiments import seeds as seeds_lib  # pylint: disable=import-outside-toplevel

  folders = {name: _file_name(name) for name, flags in variants.items() if flags}
  if group == "base" or any(not flags for flags in variants.values()):
    seeds_lib.run_all(ctx.out, {"base": []}, ctx.seeds, ctx.flags, ctx.args.jobs, 0)
  if folders:
    todo = {folders[name]: _as_flags(flags) for name, flags in variants.items() if flags}
    codes = seeds_lib.run_all(
      ctx.out / group, todo, ctx.seeds, ctx.flags, ctx.args.jobs, 0, _base_demos(ctx)
    )
    failed = {k: c for k, c in codes.items() if c}
    if failed:
      raise RuntimeError(f"{group}: runs failed {failed}; their logs are in {ctx.out / group}")
  return {
    name: {
      s: (ctx.base_dir(s) if not flags else ctx.out / group / folders[name] / f"s{s}")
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
  """The stored config of a run folder, read and checked as ``--resume`` reads it."""
  from cfjax import config as config_lib  # pylint: disable=import-outside-toplevel
  from cfjax import run_start  # pylint: disable=import-outside-toplevel

  return run_start.prepare_run_dir(config_lib.TrainConfig(out=str(run_dir), resume=True))[1]


def evaluate_executors(ctx: Ctx, seed: int, make_executors, jitter=None) -> dict:
  """``{row: metrics}`` of seed's base run (``awac_final``) under ``make_executors(config)``
  (``{row: Executor}``) on the run's held-out resets. Each (executor, jitter, episodes) is
  evaluated once per run folder (``paper-evals.json``, first filled from the run's own
  evaluation in results.json: same checkpoint, resets and code path), so the tables share
  their rows."""
  from cfjax import config as config_lib  # pylint: disable=import-outside-toplevel
  from cfjax import executors as executors_lib  # pylint: disable=import-outside-toplevel
  from cfjax import fileio, pipeline  # pylint: disable=import-outside-toplevel

  run_dir = ctx.base_dir(seed)
  config = _run_config(run_dir)
  num_envs = ctx.args.eval_envs or config.eval_envs
  path = run_dir / "paper-evals.json"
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
    plan = config_lib.plan(config).eval.replace(executors=todo, num_envs=num_envs)
    result = pipeline.evaluate_run(plan, env, policy, params, jitter=jitter, measure_arl=True)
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
# The evaluation-only tables.


def table_main(ctx: Ctx) -> pathlib.Path:
  """tab:main_results: the executors on one trained policy per seed."""
  from cfjax import executors as executors_lib  # pylint: disable=import-outside-toplevel

  train_runs(ctx, "base", {"base": []})
  per_seed = {
    seed: evaluate_executors(
      ctx, seed, lambda c: executors_lib.build(c, executors_lib.names(main_table=True))
    )
    for seed in ctx.seeds
  }
  table = aggregate(per_seed)
  body = [
    "Executors on each seed's final (AWAC) policy, the same held-out resets for every row. "
    "`savgol`, `butterworth` and `spline` run the `latest` stream through a causal filter "
    "online (closed loop); `none` executes raw chunks back to back (O = 0).",
    "",
    markdown_table(table, first="executor"),
  ]
  return _write(ctx, "main", "Main results (tab:main_results)", body, {"rows": table})


def _stabilizer_executors(config) -> dict:
  from cfjax import chunking  # pylint: disable=import-outside-toplevel

  L, O = config.chunk_len, config.overlap
  spec = chunking.ChunkSpec(L, O, 0)
  out = {"A1: O=0 (none)": chunking.make_executor("none", chunking.ChunkSpec(L, 0, 0))}
  for o in (2, 4, 8):
    if o < L and o <= L - 1:
      out[f"A1: naive overlap O={o} (latest)"] = chunking.make_executor(
        "latest", chunking.ChunkSpec(L, o, 0)
      )
  out["A2: no smoothing (latest, run's O)"] = chunking.make_executor("latest", spec)
  out["A2: + blend (O=2)"] = chunking.make_executor(
    "blend", chunking.ChunkSpec(L, min(2, L - 1), 0), blend_against=config.blend_against
  )
  for alpha in (0.1, 0.3):
    out[f"A2: + EMA (α={alpha})"] = chunking.make_executor("ema", spec, alpha=alpha)
  out["A2: blend (run's O) + EMA (α=0.3)"] = chunking.make_executor(
    "blend_ema", spec, alpha=0.3, blend_against=config.blend_against
  )
  out["chunkflow (blend, run's O)"] = chunking.make_executor(
    "blend", spec, blend_against=config.blend_against
  )
  return out


def table_stabilizers(ctx: Ctx) -> pathlib.Path:
  """tab:abl_infer_stab A1/A2: inference-time stabilisers, no retraining."""
  train_runs(ctx, "base", {"base": []})
  per_seed = {s: evaluate_executors(ctx, s, _stabilizer_executors) for s in ctx.seeds}
  table = aggregate(per_seed)
  body = [
    "A1: the trained policy executed with a naive overlap (the newest chunk wins) at O = 0, 2, "
    "4, 8. A2: lightweight smoothing on top. **Warm start** (re-using the previous chunk's "
    "latent as the next query's initialisation) is not defined for cfjax's policy head: a "
    "Gaussian MLP/transformer head maps (observation, history) to the chunk in one pass and "
    "has no latent or iterative decoder to warm-start, so that row is absent.",
    "",
    markdown_table(table, first="executor"),
  ]
  return _write(
    ctx,
    "stabilizers",
    "Inference-time stabilisers (tab:abl_infer_stab A1/A2)",
    body,
    {"rows": table},
  )


def table_jitter(ctx: Ctx) -> pathlib.Path:
  """tab:abl_infer_stab B: control-delay jitter ±j ms and inference delay d, chunkflow."""
  from cfjax import executors as executors_lib  # pylint: disable=import-outside-toplevel

  train_runs(ctx, "base", {"base": []})
  per_seed: dict[int, dict] = {}
  for seed in ctx.seeds:
    rows = {}
    for j in (0, 10, 50, 100):
      got = evaluate_executors(
        ctx,
        seed,
        lambda c: executors_lib.build(c, ["chunkflow"], delay=c.delay),
        jitter=float(j) or None,
      )
      rows[f"jitter ±{j} ms"] = got["chunkflow"]
    for d in (0, 1, 2):
      got = evaluate_executors(
        ctx, seed, lambda c, d=d: executors_lib.build(c, ["chunkflow"], delay=d)
      )
      rows[f"inference delay d={d}"] = got["chunkflow"]
    per_seed[seed] = rows
  table = aggregate(per_seed)
  body = [
    "ChunkFlow's executor on each seed's final policy. Jitter: each control step's action "
    "is applied late by a delay drawn uniformly in ±j ms (the previous action holds meanwhile; "
    "cfjax.rollouts). Inference delay d: the chunk queried at t_k arrives at t_k + d and its "
    "first d steps are frozen (the policy was trained with the run's d).",
    "",
    markdown_table(table, first="condition"),
  ]
  return _write(ctx, "jitter", "Delay robustness (tab:abl_infer_stab B)", body, {"rows": table})


OFFLINE_FILTERS = {
  "savgol": {},
  "butterworth": {},
  "smoothing_spline": {"lam": 0.01},
}


def _offline_rows(ctx: Ctx, seed: int) -> dict:
  """The recorded ``latest`` stream re-filtered offline (non-causal) and scored."""
  from cfjax import config as config_lib  # pylint: disable=import-outside-toplevel
  from cfjax import evaluation, filters, metrics, pipeline  # pylint: disable=import-outside-toplevel
  from cfjax import executors as executors_lib  # pylint: disable=import-outside-toplevel

  def compute():
    config, env, _, policy, _, params = ctx.restore(ctx.base_dir(seed))
    ex = executors_lib.build(config, ["latest"])
    plan = config_lib.plan(config).eval
    plan = plan.replace(executors=ex, num_envs=ctx.args.eval_envs or config.eval_envs)
    result = pipeline.evaluate_run(plan, env, policy, params, return_trajectories=True)
    traj = result.trajectories["latest"]
    spec = evaluation.metrics_spec(ex["latest"])
    hz = float(env.control_hz)
    rows = {}
    for name, params_ in OFFLINE_FILTERS.items():
      smoothed = filters.apply_filter(name, traj.actions, traj.valid, hz, **params_)
      scored = metrics.compute(
        np.asarray(smoothed, np.float32),
        traj.chunks,
        spec,
        mask=traj.valid,
        chunk_mask=traj.chunk_valid,
        control_hz=hz,
      )
      rows[f"offline {name} (latest)"] = {
        k: float(v) for k, v in scored.items() if np.isscalar(v) or np.ndim(v) == 0
      }
    return rows

  return _cached_eval(ctx.base_dir(seed), "filters-offline", compute)


def _filter_executors(config) -> dict:
  from cfjax import executors as executors_lib  # pylint: disable=import-outside-toplevel

  return executors_lib.build(config, ["latest", "savgol", "butterworth", "spline", "chunkflow"])


def table_filters(ctx: Ctx) -> pathlib.Path:
  """tab:ablation_filter_main: causal filters in closed loop against the blend, and the same
  filters offline on a recorded stream (labelled)."""

  train_runs(ctx, "base", {"base": []})
  per_seed = {}
  for seed in ctx.seeds:
    closed = evaluate_executors(ctx, seed, _filter_executors)
    rows = {
      "no smoothing (latest)": closed["latest"],
      "Savitzky–Golay, causal, closed loop": closed["savgol"],
      "Butterworth 2.5 Hz, causal, closed loop": closed["butterworth"],
      "smoothing spline, causal, closed loop": closed["spline"],
      "chunkflow (blend)": closed["chunkflow"],
    }
    rows.update(_offline_rows(ctx, seed))
    per_seed[seed] = rows
  table = aggregate(per_seed)
  body = [
    "Closed loop: the filter runs inside the rollout on the `latest` stream (what the robot "
    "executes is the filtered action; cfjax.filters.causal_filter: Savitzky–Golay 5/2 at the "
    "newest sample, Butterworth order 2 at 2.5 Hz, a cubic smoothing spline over the last 8 "
    "actions). **Offline** rows re-filter the recorded `latest` stream afterwards with the "
    "zero-phase (non-causal) filters of cfjax.filters; the episode is not re-simulated, so "
    "their Success is the unfiltered stream's and only the smoothness columns change.",
    "",
    markdown_table(table, first="method"),
  ]
  return _write(
    ctx,
    "filters",
    "Post-hoc filters against the blend (tab:ablation_filter_main)",
    body,
    {"rows": table},
  )


# ----------------------------------------------------------------------------------------------
# The retraining tables.


def _factor(variant: str) -> str:
  """The flag a variant changes, from its row name: ``"L=8 (O=6)"`` -> ``"L"``."""
  return variant.split("=")[0]


def factors() -> list[str]:
  """Every factor the retraining tables vary (``--factors`` picks among them)."""
  names = [_factor(n) for make in TRAINED.values() for n, flags in make().items() if flags]
  return list(dict.fromkeys(names))


def _variants(ctx: Ctx, variants: Variants) -> Variants:
  """The rows to run: the default (no flags) and, with ``--factors``, only those factors' rows;
  ``--quick``: the first two."""
  if ctx.args.factors:
    keep = set(ctx.args.factors.split(","))
    variants = {k: v for k, v in variants.items() if not v or _factor(k) in keep}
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


def table_trained(ctx: Ctx, table: str) -> pathlib.Path:
  """hyper / history: one retrained variant per row, chunkflow on its final policy."""
  runs = train_runs(ctx, table, _variants(ctx, TRAINED[table]()))
  agg = aggregate(_final_rows(runs))
  title = {
    "hyper": "Hyper-parameters, one factor at a time (tab:ablation_hyper)",
    "history": "History length p (tab:ablation_historylen)",
  }[table]
  note = {
    "hyper": "Each row retrains the whole pipeline with one flag changed from the defaults "
    "(L = 10, O = 8, λ_TV = λ_D2 = 0.005, λ_B = 0.03, λ_prior = 2e-4). The paper's L = 8, O = 8 "
    "row has S = L - O = 0, which no executor can run: L = 8 uses O = 6 (S = 2, as the default).",
    "history": "Each row retrains with history length p; 'no corruption/SS' sets q = σ = 0 "
    "and α_max = 0 (no drop, no noise, no scheduled sampling).",
  }[table]
  if ctx.args.factors:
    note += f" Only the default row and the factors {ctx.args.factors} (--factors) were run."
  body = [note, "", markdown_table(agg, first="variant")]
  return _write(ctx, table, title, body, {"rows": agg, "runs": _paths(runs)})


def _paths(runs):
  return {name: {str(s): str(p) for s, p in by_seed.items()} for name, by_seed in runs.items()}


def _rl_run(ctx: Ctx, seed: int, name: str, flags: dict[str, Any]) -> dict:
  """AWAC variant ``flags`` (config overrides) from seed's BC checkpoint of the base run
  (resumable folder)."""
  from cfjax import config as config_lib  # pylint: disable=import-outside-toplevel
  from cfjax import checkpoint as ckpt  # pylint: disable=import-outside-toplevel
  from cfjax import fileio, pipeline  # pylint: disable=import-outside-toplevel
  from cfjax.logging_utils import RunLogger  # pylint: disable=import-outside-toplevel

  if not flags:
    return _jsonable_row(_results(ctx.base_dir(seed))["final"]["chunkflow"])
  folder = ctx.out / "rl" / _file_name(name) / f"s{seed}"
  done = _folder(folder).results
  if done.is_file():
    return json.loads(done.read_text(encoding="utf-8"))["final"]["chunkflow"]
  base, env, demos, policy, critics, bc_params = ctx.restore(ctx.base_dir(seed), "bc_final")
  config = dataclasses.replace(base, **flags)
  folder.mkdir(parents=True, exist_ok=True)
  with RunLogger(folder) as log, ckpt.open_run_checkpoints(folder, max_to_keep=1) as manager:
    plan = config_lib.plan(config)
    meta = pipeline.run_meta(config, env, policy.config)
    params = pipeline.run_awac(
      plan.awac, env, policy, critics, bc_params, demos, manager, meta, log=log
    )
    final = plan.bc_eval.replace(num_envs=ctx.args.eval_envs or config.eval_envs)
    result = pipeline.evaluate_run(final, env, policy, params, log=log)
  row = _jsonable_row(result.table["chunkflow"])
  fileio.write_json_atomic(done, {"final": {"chunkflow": row}, "flags": _as_flags(flags)})
  return row


def table_rl(ctx: Ctx) -> pathlib.Path:
  """tab:ablation_rl_merged: the AWAC stage's terms, from the same BC checkpoint per seed."""
  train_runs(ctx, "base", {"base": []})
  variants = _variants(ctx, RL_VARIANTS)
  per_seed = {}
  for seed in ctx.seeds:
    rows = {"BC only (no AWAC)": _jsonable_row(_results(ctx.base_dir(seed))["bc"]["chunkflow"])}
    for name, flags in variants.items():
      rows[name] = _rl_run(ctx, seed, name, flags)
    per_seed[seed] = rows
  agg = aggregate(per_seed)
  body = [
    "Every AWAC row fine-tunes the same BC checkpoint of each seed's base run (so the rows "
    "differ by the AWAC stage alone); 'AWAC (ours)' is the base run's own AWAC stage. "
    "'w/o continuity & seam' drops λ_TV, λ_D2, λ_B from AWAC's actor loss only "
    "(`--awac-smoothness=false`).",
    "",
    markdown_table(agg, first="variant"),
  ]
  return _write(ctx, "rl", "RL fine-tuning ablation (tab:ablation_rl_merged)", body, {"rows": agg})


# ----------------------------------------------------------------------------------------------
# Figures and the seam bound, from the hyper runs.


def _spectrum_and_seams(ctx: Ctx, run_dir: pathlib.Path) -> dict:
  """PSD of Δã (chunkflow) and the mean squared raw seam discrepancy ‖δ‖² of one run."""
  from cfjax import config as config_lib  # pylint: disable=import-outside-toplevel
  from cfjax import chunking, pipeline, spectra  # pylint: disable=import-outside-toplevel

  def compute():
    config, env, _, policy, _, params = ctx.restore(run_dir)
    plan = config_lib.plan(config).bc_eval  # chunkflow
    plan = plan.replace(num_envs=ctx.args.eval_envs or config.eval_envs)
    result = pipeline.evaluate_run(plan, env, policy, params, return_trajectories=True)
    traj = result.trajectories["chunkflow"]
    freqs, power = spectra.psd(
      np.asarray(traj.actions), float(env.control_hz), order=1, mask=np.asarray(traj.valid)
    )
    spec = config.spec
    chunks, cmask = np.asarray(traj.chunks), np.asarray(traj.chunk_valid) > 0
    sq = []
    if spec.O > 0 and chunks.shape[1] > 1:
      import jax  # pylint: disable=import-outside-toplevel

      seam = jax.vmap(jax.vmap(lambda a, b: chunking.seam_discrepancy(a, b, spec)))
      delta = np.asarray(seam(chunks[:, :-1], chunks[:, 1:]))  # [B, K-1, O, A]
      both = cmask[:, 1:] & cmask[:, :-1]
      sq = np.sum(delta**2, axis=(-1, -2))[both].tolist()
    return {
      "freqs": [float(f) for f in freqs],
      "power": [float(p) for p in power],
      "seam_sq": float(np.mean(sq)) if sq else float("nan"),
      "S": spec.S,
      "L": spec.L,
      "O": spec.O,
    }

  return _cached_eval(run_dir, "spectrum", compute)


def _geometry_variants(ctx: Ctx) -> Variants:
  keep = {
    k: v for k, v in _hyper_variants().items() if k == "default" or k.startswith(("O=", "L="))
  }
  return _variants(ctx, keep)


def common_grid(curves: list[dict]) -> tuple[np.ndarray, np.ndarray]:
  """``(freqs [F], power [seeds, F])``: every seed's PSD on the coarsest seed's frequency grid
  (linear interpolation). Welch's grid follows each run's shortest episode (episodes end at
  success, :func:`cfjax.spectra.psd`), so the seeds of one variant rarely share it."""
  grid = np.asarray(min((c["freqs"] for c in curves), key=len), float)
  return grid, np.array([np.interp(grid, c["freqs"], c["power"]) for c in curves], float)


def table_spectrum(ctx: Ctx) -> pathlib.Path:
  """fig:hf_plot: PSD of Δã of the O and L variants, seed spread shaded, 2.5-5 Hz marked."""
  import matplotlib  # pylint: disable=import-outside-toplevel

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel

  runs = train_runs(ctx, "hyper", _geometry_variants(ctx))
  curves = {
    name: [_spectrum_and_seams(ctx, p) for p in by_seed.values()] for name, by_seed in runs.items()
  }
  fig, ax = plt.subplots(figsize=(6.5, 4))
  payload = {}
  for name, per_seed in curves.items():
    freqs, power = common_grid(per_seed)
    mean = power.mean(0)
    ax.semilogy(freqs[1:], mean[1:], label=name)
    if len(per_seed) > 1:
      ax.fill_between(freqs[1:], power.min(0)[1:], power.max(0)[1:], alpha=0.2)
    payload[name] = {"freqs": freqs.tolist(), "mean": mean.tolist(), "per_seed": power.tolist()}
  ax.axvspan(2.5, 5.0, color="0.9", zorder=0, label="2.5–5 Hz")
  ax.set_xlabel("frequency (Hz)")
  ax.set_ylabel("PSD of Δã")
  ax.legend(fontsize=8)
  fig.tight_layout()
  fig.savefig(ctx.out / "spectrum.png", dpi=120)
  plt.close(fig)
  body = [
    "PSD (Welch) of the executed action differences Δã of chunkflow on each variant's final "
    "policy; the line is the mean over seeds, the shading spans the seeds' min to max (each "
    "seed's PSD linearly interpolated onto the coarsest seed's frequency grid); the "
    "grey band is 2.5–5 Hz (the upper half of the 10 Hz control's band).",
    "",
    "![spectrum](spectrum.png)",
  ]
  return _write(ctx, "spectrum", "Spectrum of Δã (fig:hf_plot)", body, {"curves": payload})


def table_pareto(ctx: Ctx) -> pathlib.Path:
  """fig:pareto: success against MSD-Δ²a and against HF_ratio over the hyper variants."""
  import matplotlib  # pylint: disable=import-outside-toplevel

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel

  from cfjax import tables  # pylint: disable=import-outside-toplevel

  runs = train_runs(ctx, "hyper", _variants(ctx, _hyper_variants()))
  agg = aggregate(_final_rows(runs))
  fig, axes = plt.subplots(1, 2, figsize=(10, 4))
  for ax, key in zip(axes, ("msd2", "hf_ratio")):
    for name, m in agg.items():
      ax.errorbar(
        m[key]["mean"],
        m["success"]["mean"],
        xerr=_finite(m[key]["ci95"]),
        yerr=_finite(m["success"]["ci95"]),
        fmt="o",
        capsize=3,
      )
      ax.annotate(name, (m[key]["mean"], m["success"]["mean"]), fontsize=7)
    ax.set_xlabel(tables.header(key) + " (lower is smoother)")
    ax.set_ylabel("success")
  fig.tight_layout()
  fig.savefig(ctx.out / "pareto.png", dpi=120)
  plt.close(fig)
  body = [
    "Each point is one `hyper` variant (chunkflow on its final policy): mean over seeds with "
    "95% CI bars.",
    "",
    "![pareto](pareto.png)",
    "",
    markdown_table(agg, columns=("success", "msd2", "hf_ratio"), first="variant"),
  ]
  return _write(ctx, "pareto", "Success against smoothness (fig:pareto)", body, {"rows": agg})


def _finite(x: float) -> float:
  return 0.0 if x is None or math.isnan(x) else x


def table_seam_theory(ctx: Ctx) -> pathlib.Path:
  """The measured mean ‖δ‖² against the stride S = L - O, beside the O(S²) bound."""
  runs = train_runs(ctx, "hyper", _geometry_variants(ctx))
  rows = {}
  for name, by_seed in runs.items():
    got = [_spectrum_and_seams(ctx, p) for p in by_seed.values()]
    sq = [g["seam_sq"] for g in got if not math.isnan(g["seam_sq"])]
    if not sq:
      continue  # O = 0: no overlap, no seam discrepancy
    rows[name] = {
      "S": got[0]["S"],
      "L": got[0]["L"],
      "O": got[0]["O"],
      "seam_sq": common.summary(sq),
      # the bound is on one position's E‖δ_t‖²; the sum runs over the O positions
      "seam_sq_per_position": common.summary([v / got[0]["O"] for v in sq]),
    }
  # The bound says E‖δ_t‖² <= C S² (paper, seam theorem); C fitted by least squares through 0.
  s2 = np.array([r["S"] ** 2 for r in rows.values()], float)
  y = np.array([r["seam_sq_per_position"]["mean"] for r in rows.values()], float)
  c = float(np.dot(s2, y) / np.dot(s2, s2)) if len(rows) else float("nan")
  lines = [
    "| variant | L | O | S | Σ_j ‖δ_j‖² (95% CI) | per position (95% CI) | per position / S² "
    "| C·S² (fit) |",
    "|---|---:|---:|---:|---:|---:|---:|---:|",
  ]
  for name, r in sorted(rows.items(), key=lambda kv: kv[1]["S"]):
    m, per = r["seam_sq"], r["seam_sq_per_position"]
    lines.append(
      f"| {name} | {r['L']} | {r['O']} | {r['S']} | {common.format_ci(m, 4)} | "
      f"{common.format_ci(per, 4)} | {per['mean'] / r['S'] ** 2:.4f} | {c * r['S'] ** 2:.4f} |"
    )
  body = [
    "δ_k[j] = c_k[j] - c_{k-1}[j + S], j < O: the overlap of consecutive raw chunks "
    "(cfjax.chunking.seam_discrepancy); Σ_j ‖δ_j‖² sums over the O positions and the action "
    "dimensions, averaged over the seams of chunkflow's held-out episodes; 'per position' "
    "divides it by O. The paper bounds one position's E‖δ_t‖² by O(S²) under smoothness "
    "assumptions; the last column is C·S² with C fitted through the origin on the per-position "
    "means, and a constant 'per position / S²' column is what the bound's rate predicts.",
    "",
    "\n".join(lines),
  ]
  return _write(
    ctx, "seam_theory", "Seam discrepancy against the stride", body, {"rows": rows, "C": c}
  )


# ----------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(
    prog="python -m experiments.paper", description=__doc__.split("\n")[0]
  )
  parser.add_argument("table", choices=TABLES)
  parser.add_argument("--env", default="arm_insert")
  parser.add_argument("--seeds", default="", help="default 0,1,2 (with --quick: 0)")
  parser.add_argument("--preset", default="cpu", choices=("cpu", "gpu"))
  parser.add_argument(
    "--quick", action="store_true", help="the quick preset (cfjax.presets): checks the path only"
  )
  parser.add_argument("--out", default="", help="default runs/paper-<env>-<preset>[-quick]")
  parser.add_argument("--jobs", type=int, default=1, help="training runs at once (processes)")
  parser.add_argument("--eval-envs", type=int, default=0, help="default: each run's")
  parser.add_argument("--flags", default="", help="more cfjax.train flags for every run")
  parser.add_argument(
    "--factors",
    default="",
    help="retraining tables (hyper, history, pareto, spectrum, seam_theory): only the default "
    f"row and these factors' rows, comma-separated, from {','.join(factors())}; default all",
  )
  return parser


def seeds_of(args: argparse.Namespace) -> list[int]:
  """``--seeds``, or its default: 0, 1, 2 (seed 0 alone with ``--quick``, which checks a path)."""
  return common.parse_seeds(args.seeds or ("0" if args.quick else "0,1,2"))


RUNNERS = {
  "main": table_main,
  "stabilizers": table_stabilizers,
  "jitter": table_jitter,
  "filters": table_filters,
  "hyper": lambda ctx: table_trained(ctx, "hyper"),
  "history": lambda ctx: table_trained(ctx, "history"),
  "rl": table_rl,
  "spectrum": table_spectrum,
  "pareto": table_pareto,
  "seam_theory": table_seam_theory,
}


def main(argv=None) -> int:
  parser = build_parser()
  args = parser.parse_args(argv)
  args.argv = list(sys.argv[1:] if argv is None else argv)
  try:
    seeds = seeds_of(args)
  except ValueError as e:
    parser.error(str(e))
  if args.jobs < 1:
    parser.error(f"--jobs must be >= 1, got {args.jobs}")
  unknown = sorted(set(filter(None, args.factors.split(","))) - set(factors()))
  if unknown:
    parser.error(f"--factors: unknown {unknown}; choose from {factors()}")
  default = f"runs/paper-{args.env}-{args.preset}" + ("-quick" if args.quick else "")
  out = pathlib.Path(args.out or default).absolute()
  out.mkdir(parents=True, exist_ok=True)
  # The table and its runs share one compilation cache (they compile the same programs).
  common.share_compilation_cache(out / ".jax_cache")
  preset = "quick" if args.quick else args.preset  # cfjax.presets
  flags = [f"--env={args.env}", f"--preset={preset}", *common.as_flags(args.flags)]
  try:
    common.train_config(flags)  # refuse bad flags before any run starts
  except (ValueError, SystemExit) as e:
    parser.error(f"bad run flags {flags}: {e}")
  start = time.time()
  path = RUNNERS[args.table](Ctx(args=args, out=out, seeds=seeds, flags=flags))
  print(f"[paper] {args.table}: {path} in {time.time() - start:.0f} s", flush=True)
  return 0


if __name__ == "__main__":
  sys.exit(main())
