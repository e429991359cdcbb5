"""The ChunkFlow paper's tables and figures, each as one command over cfjax's envs.

  python -m experiments.paper TABLE[,TABLE...] [--env arm_insert] [--seeds 0,1,2]
      [--preset cpu|gpu] [--quick] [--out DIR] [--jobs N] [--cores-per-job K] [--eval-envs N]

TABLE is one of :data:`TABLES` (after the paper's labels); several, comma-separated, train
every run they need in one pool of ``--jobs`` processes first (:func:`training_groups`; each
pinned to its own ``K`` cores with ``--cores-per-job``), then write each table:

* ``main`` (tab:main_results), ``stabilizers`` (tab:abl_infer_stab A1/A2), ``jitter``
  (tab:abl_infer_stab B) and ``filters`` (tab:ablation_filter_main) evaluate the ``awac_final``
  checkpoints of the base runs ``DIR/base/s<seed>`` (one ``python -m cfjax.train`` run per
  seed, trained first if missing) under other executors: no retraining.
* ``hyper`` (tab:ablation_hyper), ``history`` (tab:ablation_historylen) retrain one variant
  per row (``DIR/<table>/<variant>/s<seed>``, whole pipeline runs); ``rl``
  (tab:ablation_rl_merged) fine-tunes each seed's BC checkpoint of the base run again per
  variant (``DIR/rl/<variant>/s<seed>``); ``factorial`` crosses training (the base run's
  seam-aware recipe, and ``DIR/factorial/plain/s<seed>`` without λ_TV, λ_D2, λ_B and history
  corruption) with five executors, paired over seeds.
* ``spectrum`` (fig:hf_plot), ``pareto`` (fig:pareto) and ``seam_theory`` are read from the
  ``hyper`` runs (trained first if missing).
* ``latency`` (issue 27, not in the paper): both chunk heads (the base runs, Gaussian,
  ``DIR/latency/flow/s<seed>`` with ``--policy-head=flow`` and ``DIR/latency/flow_rtc_train``
  trained with training-time RTC's clean prefix) under every executor at inference delays
  d = 0..4, and each executor's largest d keeping 90% of its d = 0 success.

Every run is a folder: a finished one is reused, a killed one resumed, so a killed table
continues where it stopped. Every cell is mean ± 95% CI over seeds (Student t); the command,
machine and versions are printed under each table. ``--quick`` shrinks everything to the
``quick`` preset (tiny networks, a few episodes, the first variants of each table, seed 0 unless
``--seeds`` says otherwise) to check the path end to end; its numbers mean nothing. Writes
``DIR/TABLE.md``, ``DIR/TABLE.json`` (and PNGs).

The package: :mod:`~experiments.paper.base` (the context, the runs, cached evaluations,
aggregation, Markdown), one module per kind of table (:mod:`~experiments.paper.eval_tables`,
:mod:`~experiments.paper.trained_tables`, :mod:`~experiments.paper.figures`), and the command
line here (``python -m experiments.paper``).
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

from experiments import common
from experiments.paper.base import TABLES, Ctx, Variants, _variants, aggregate, markdown_table
from experiments.paper.base import run_groups, train_runs
from experiments.paper.eval_tables import table_filters, table_jitter, table_main
from experiments.paper.eval_tables import LATENCY_HEADS, table_latency, table_stabilizers
from experiments.paper.figures import _geometry_variants, table_pareto, table_seam_theory
from experiments.paper.figures import table_spectrum
from experiments.paper.trained_tables import FACTORIAL_TRAINING, TRAINED, _hyper_variants
from experiments.paper.trained_tables import factors, table_factorial, table_rl, table_trained

__all__ = ["TABLES", "Ctx", "aggregate", "markdown_table", "train_runs", "main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(
    prog="python -m experiments.paper", description=__doc__.split("\n")[0]
  )
  parser.add_argument("table", help=f"one or several, comma-separated, of {', '.join(TABLES)}")
  parser.add_argument("--env", default="arm_insert")
  parser.add_argument("--seeds", default="", help="default 0,1,2 (with --quick: 0)")
  parser.add_argument("--preset", default="cpu", choices=("cpu", "gpu"))
  parser.add_argument(
    "--quick", action="store_true", help="the quick preset (cfjax.presets): checks the path only"
  )
  parser.add_argument("--out", default="", help="default runs/paper-<env>-<preset>[-quick]")
  parser.add_argument("--jobs", type=int, default=1, help="training runs at once (processes)")
  parser.add_argument(
    "--cores-per-job", type=int, default=0, help="pin each training run to K cores (0: no pinning)"
  )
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
  "factorial": table_factorial,
  "spectrum": table_spectrum,
  "pareto": table_pareto,
  "seam_theory": table_seam_theory,
  "latency": table_latency,
}


def training_groups(ctx: Ctx, table: str) -> list[tuple[str, Variants]]:
  """``[(group, variants)]``: the retrained runs ``table`` reads besides the base runs (the
  ones its :func:`train_runs` call asks for), so that several tables share one pool."""
  if table in TRAINED:
    return [(table, _variants(ctx, TRAINED[table]()))]
  if table == "factorial":
    return [("factorial", FACTORIAL_TRAINING)]
  if table in ("spectrum", "seam_theory"):
    return [("hyper", _geometry_variants(ctx))]
  if table == "pareto":
    return [("hyper", _variants(ctx, _hyper_variants()))]
  if table == "latency":
    return [("latency", LATENCY_HEADS)]
  return []


def main(argv=None) -> int:
  parser = build_parser()
  args = parser.parse_args(argv)
  args.argv = list(sys.argv[1:] if argv is None else argv)
  try:
    seeds = seeds_of(args)
  except ValueError as e:
    parser.error(str(e))
  tables = args.table.split(",")
  unknown_tables = [t for t in tables if t not in TABLES]
  if unknown_tables or not tables:
    parser.error(
      f"table: unknown {unknown_tables or [args.table]}; choose from {', '.join(TABLES)}"
    )
  if args.jobs < 1 or args.cores_per_job < 0:
    parser.error(
      f"--jobs must be >= 1 and --cores-per-job >= 0, got {args.jobs}, {args.cores_per_job}"
    )
  unknown = sorted(set(filter(None, args.factors.split(","))) - set(factors()))
  if unknown:
    parser.error(f"--factors: unknown {unknown}; choose from {factors()}")
  if args.eval_envs < 0:
    parser.error(f"--eval-envs must be >= 1 (or 0: each run's), got {args.eval_envs}")
  default = f"runs/paper-{args.env}-{args.preset}" + ("-quick" if args.quick else "")
  out = pathlib.Path(args.out or default).absolute()
  if out.exists() and not out.is_dir():
    parser.error(f"--out={out} is a file; give a folder for the table and its runs")
  preset = "quick" if args.quick else args.preset  # cfjax.presets
  flags = [f"--env={args.env}", f"--preset={preset}", *common.as_flags(args.flags)]
  try:  # refuse bad flags and an unknown env before any run starts
    from cfjax import run_env  # pylint: disable=import-outside-toplevel

    run_env.check_env(common.train_config(flags))
  except ValueError as e:
    parser.error(f"bad run flags {flags}: {e}")
  out.mkdir(parents=True, exist_ok=True)
  # The table and its runs share one compilation cache (they compile the same programs).
  common.share_compilation_cache(out / ".jax_cache")
  ctx = Ctx(args=args, out=out, seeds=seeds, flags=flags)
  if len(tables) > 1:
    run_groups(ctx, [group for t in tables for group in training_groups(ctx, t)])
  for table in tables:
    start = time.time()
    path = RUNNERS[table](ctx)
    print(f"[paper] {table}: {path} in {time.time() - start:.0f} s", flush=True)
  return 0
