"""The retraining tables: ``hyper`` and ``history`` retrain one variant per row; ``rl``
fine-tunes each seed's BC checkpoint again per AWAC variant."""

from __future__ import annotations

import dataclasses
import json
import pathlib
from collections.abc import Callable
from typing import Any


from experiments.paper.base import (
  Ctx,
  Variants,
  _as_flags,
  _factor,
  _file_name,
  _final_rows,
  _folder,
  _jsonable_row,
  _paths,
  _results,
  _variants,
  _write,
  aggregate,
  effects_markdown,
  markdown_table,
  paired_effects,
  train_runs,
)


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


TRAINED = {"hyper": _hyper_variants, "history": _history_variants}


def factors() -> list[str]:
  """Every factor the retraining tables and ``rl`` vary (``--factors`` picks among them)."""
  tables = [make() for make in TRAINED.values()] + [RL_VARIANTS]
  names = [_factor(n, flags) for rows in tables for n, flags in rows.items() if flags]
  return list(dict.fromkeys(names))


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


def _rl_run(ctx: Ctx, seed: int, name: str, flags: dict[str, Any]) -> dict:
  """AWAC variant ``flags`` (config overrides) from seed's BC checkpoint of the base run
  (resumable folder)."""
  if not flags:
    return _jsonable_row(_results(ctx.base_dir(seed))["final"]["chunkflow"])
  return awac_from_bc(ctx, seed, ctx.out / "rl" / _file_name(name) / f"s{seed}", flags)


def awac_from_bc(
  ctx: Ctx,
  seed: int,
  folder: pathlib.Path,
  flags: dict[str, Any],
  params_fn: Callable[[Any], Any] | None = None,
) -> dict:
  """The chunkflow row of AWAC (config overrides ``flags``) fine-tuning seed's ``bc_final``
  of the base run, its params first passed through ``params_fn``; computed once into
  ``folder`` (its ``results.json`` is reused)."""
  from cfjax import config as config_lib  # pylint: disable=import-outside-toplevel
  from cfjax import checkpoint as ckpt  # pylint: disable=import-outside-toplevel
  from cfjax import fileio, pipeline  # pylint: disable=import-outside-toplevel
  from cfjax.logging_utils import RunLogger  # pylint: disable=import-outside-toplevel

  done = _folder(folder).results
  if done.is_file():
    return json.loads(done.read_text(encoding="utf-8"))["final"]["chunkflow"]
  base, env, demos, policy, critics, bc_params = ctx.restore(ctx.base_dir(seed), "bc_final")
  if params_fn is not None:
    bc_params = params_fn(bc_params)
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


# The factorial: ChunkFlow's training-side terms × the executors (docs/results.md).
FACTORIAL_TRAINING: Variants = {
  "seam-aware": {},  # the defaults: the paper's λ's and history corruption
  "plain": {
    "lambda_tv": 0.0,
    "lambda_d2": 0.0,
    "lambda_b": 0.0,
    "hist_drop": 0.0,
    "hist_noise": 0.0,
    "alpha_max": 0.0,
  },
}
FACTORIAL_EXECUTORS = (
  "chunkflow",
  "temporal_ensemble_stride",
  "temporal_ensemble",
  "latest",
  "none",
)
# (metric, +1 higher is better / -1 lower is better) of the effect tables.
FACTORIAL_METRICS = (("success", +1), ("msd2", -1), ("bjump", -1), ("tv_l1", -1))


def factorial_effects(agg: dict) -> dict:
  """Paired differences over seeds (:func:`paired_effects`) of :func:`aggregate`'s factorial
  rows (``"<training>, <executor>"``): ``training`` is seam-aware - plain within each executor,
  ``executor`` is chunkflow - each other executor within each training; ``{effect: {row:
  {metric: difference}}}``."""
  first, second = FACTORIAL_TRAINING
  training = paired_effects(
    agg,
    {ex: (f"{first}, {ex}", f"{second}, {ex}") for ex in FACTORIAL_EXECUTORS},
    FACTORIAL_METRICS,
  )
  executor = paired_effects(
    agg,
    {
      f"{t}: chunkflow - {ex}": (f"{t}, chunkflow", f"{t}, {ex}")
      for t in FACTORIAL_TRAINING
      for ex in FACTORIAL_EXECUTORS[1:]
    },
    FACTORIAL_METRICS,
  )
  return {"training": training, "executor": executor}


def table_factorial(ctx: Ctx) -> pathlib.Path:
  """Training {seam-aware, plain} × execution (:data:`FACTORIAL_EXECUTORS`) after AWAC, paired
  over seeds: whether seam-aware training matters, within each executor."""
  runs = train_runs(ctx, "factorial", FACTORIAL_TRAINING)  # both trainings (--factors aside)
  per_seed: dict[int, dict] = {}
  for name, by_seed in runs.items():
    for seed, folder in by_seed.items():
      final = _results(folder)["final"]
      missing = [ex for ex in FACTORIAL_EXECUTORS if ex not in final]
      if missing:
        raise ValueError(
          f"factorial: {folder} was evaluated without the executors {missing}; run it with "
          f"--eval-executors including {','.join(FACTORIAL_EXECUTORS)}"
        )
      for ex in FACTORIAL_EXECUTORS:
        per_seed.setdefault(seed, {})[f"{name}, {ex}"] = _jsonable_row(final[ex])
  agg = aggregate(per_seed)
  effects = factorial_effects(agg)
  plain = ", ".join(f"{k}={v:g}" for k, v in FACTORIAL_TRAINING["plain"].items())
  body = [
    "Training: 'seam-aware' is the base run (the defaults: the paper's λ_TV, λ_D2, λ_B, and "
    "history corruption with scheduled sampling where the run has a history, p > 0: the CLI "
    "default is p = 0, `--flags history-len=4` gives the paper's); 'plain' retrains with "
    f"{plain} (so AWAC's continuity and seam terms are 0 too). Both after AWAC, the same "
    "demonstrations and held-out resets per seed; every executor runs on the same final "
    "policy of each run.",
    "",
    markdown_table(agg, first="training, executor"),
    "",
  ]
  if effects:
    body += [
      "Training effect (seam-aware - plain) within each executor, paired over seeds (95% CI; "
      "'first' = seam-aware better; where the interval holds 0, about how many paired seeds "
      "would resolve the measured mean difference at the measured spread):",
      "",
      effects_markdown(effects["training"], "executor", FACTORIAL_METRICS),
      "",
      "Executor effect (chunkflow - other) within each training, paired over seeds ('first' = "
      "chunkflow better):",
      "",
      effects_markdown(effects["executor"], "training: pair", FACTORIAL_METRICS),
    ]
  payload = {"rows": agg, "effects": effects, "runs": _paths(runs)}
  return _write(
    ctx, "factorial", "Seam-aware training × executor (the paper's claim)", body, payload
  )
