"""How far AWAC's result moves when its starting point moves by a rounding error.

Two commits whose BC stages are bitwise identical can still give AWAC results 6-13 points apart
(docs/results.md, "AWAC drift"), and the first AWAC loss differing in its 7th digit was the
first sign of the difference. This asks whether such a difference is enough by itself: for each
seed's base run of an ``experiments.paper`` folder, AWAC is fine-tuned again from the run's own
``bc_final`` twice with the current code: once as it is (``rerun``: against the run's recorded
AWAC stage, what the code changed since the run), and once from the BC params with every entry
multiplied by ``1 + scale·ε`` (ε ~ N(0, 1), fixed per seed; ``perturbed``: the spread a
last-digit change alone causes). Every row is the chunkflow executor on the final policy, on
the run's evaluation episodes.

  python -m experiments.awac_sensitivity runs/paper-arm_insert-cpu --seeds 0,1,2

Writes ``OUT/<row>/s<seed>`` (one resumable AWAC folder per row and seed) and ``OUT.{json,md}``
(default ``OUT = DIR/awac_sensitivity``), naming the machine.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

from experiments import common

METRICS = (("success", +1), ("msd2", -1), ("bjump", -1))


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(
    prog="python -m experiments.awac_sensitivity", description=__doc__.split("\n")[0]
  )
  parser.add_argument("dir", help="an experiments.paper folder with base/s<seed> runs")
  parser.add_argument("--seeds", default="0,1,2")
  parser.add_argument("--scale", type=float, default=1e-7, help="relative size of ε's step")
  parser.add_argument("--eval-envs", type=int, default=0, help="default: each run's")
  parser.add_argument(
    "--out", default="", help="OUT/<row>/s<seed>, OUT.json, OUT.md (default DIR/awac_sensitivity)"
  )
  return parser


def perturbed(params, key, scale: float):
  """``params`` with each floating entry ``x`` made ``x · (1 + scale · ε)``, ε ~ N(0, 1)
  independent per entry (one key per leaf, folded from ``key``)."""
  import jax  # pylint: disable=import-outside-toplevel
  import jax.numpy as jnp  # pylint: disable=import-outside-toplevel

  leaves, treedef = jax.tree_util.tree_flatten(params)
  out = []
  for i, leaf in enumerate(leaves):
    if jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating):
      eps = jax.random.normal(jax.random.fold_in(key, i), jnp.shape(leaf), jnp.asarray(leaf).dtype)
      leaf = leaf * (1 + scale * eps)
    out.append(leaf)
  return jax.tree_util.tree_unflatten(treedef, out)


def rows_of_seed(ctx, seed: int, scale: float, folder: pathlib.Path) -> dict[str, dict]:
  """``{row: chunkflow metrics}``: the recorded AWAC stage, the rerun and the perturbed one
  (their AWAC folders in ``folder``)."""
  import jax  # pylint: disable=import-outside-toplevel

  from experiments.paper import base, trained_tables  # pylint: disable=import-outside-toplevel

  key = jax.random.PRNGKey(seed)
  return {
    "recorded": base._jsonable_row(base._results(ctx.base_dir(seed))["final"]["chunkflow"]),
    "rerun": trained_tables.awac_from_bc(ctx, seed, folder / "rerun" / f"s{seed}", {}),
    f"perturbed {scale:g}": trained_tables.awac_from_bc(
      ctx,
      seed,
      folder / f"perturbed-{scale:g}" / f"s{seed}",
      {},
      lambda params: perturbed(params, key, scale),
    ),
  }


def effects(agg: dict, scale: float) -> dict:
  """Paired differences over seeds: ``rerun - recorded`` and ``perturbed - rerun``, with the
  mean absolute per-seed change of each."""
  out = {}
  for name, (a, b) in {
    "rerun - recorded": ("rerun", "recorded"),
    "perturbed - rerun": (f"perturbed {scale:g}", "rerun"),
  }.items():
    out[name] = {}
    for metric, sense in METRICS:
      first, second = agg[a][metric]["per_seed"], agg[b][metric]["per_seed"]
      diff = common.paired_difference(first, second, sense)
      diff["mean_abs"] = sum(abs(first[s] - second[s]) for s in first) / len(first)
      out[name][metric] = diff
  return out


def main(argv=None) -> int:
  parser = build_parser()
  args = parser.parse_args(argv)
  try:
    seeds = common.parse_seeds(args.seeds)
  except ValueError as e:
    parser.error(str(e))
  if not 0 < args.scale < 1:
    parser.error(f"--scale must be in (0, 1), got {args.scale}")
  if args.eval_envs < 0:
    parser.error(f"--eval-envs must be >= 1 (or 0: each run's), got {args.eval_envs}")
  root = pathlib.Path(args.dir).absolute()
  missing = [s for s in seeds if not (root / "base" / f"s{s}" / "results.json").is_file()]
  if missing:
    parser.error(f"{root}: no finished base run for seeds {missing} (base/s<seed>/results.json)")
  from experiments import paper  # pylint: disable=import-outside-toplevel

  common.share_compilation_cache(root / ".jax_cache")
  ctx = paper.Ctx(args=args, out=root, seeds=seeds, flags=[])
  out = pathlib.Path(args.out).absolute() if args.out else root / "awac_sensitivity"
  per_seed = {s: rows_of_seed(ctx, s, args.scale, out) for s in seeds}
  agg = paper.aggregate(per_seed)
  diffs = effects(agg, args.scale)
  lines = [
    "| difference | " + " | ".join(f"{m} (paired, 95% CI)" for m, _ in METRICS) + " |",
    "|---|" + "---|" * len(METRICS),
  ]
  for name, by_metric in diffs.items():
    cells = [
      f"{d['diff_mean']:+.4g} ± {d['diff_ci95']:.2g} (mean abs {d['mean_abs']:.3g})"
      for d in by_metric.values()
    ]
    lines.append(f"| {name} | " + " | ".join(cells) + " |")
  body = [
    "AWAC again from each seed's bc_final with the current code: 'rerun' as it is, "
    f"'perturbed {args.scale:g}' from BC params × (1 + {args.scale:g}·ε); 'recorded' is the "
    "base run's own AWAC stage. Chunkflow executor on the final policy.",
    "",
    paper.markdown_table(agg, columns=[m for m, _ in METRICS], first="AWAC"),
    "",
    *lines,
  ]
  common.publish(
    out,
    "experiments.awac_sensitivity",
    argv,
    "AWAC's sensitivity to a rounding-size change of its start",
    body,
    {"seeds": seeds, "scale": args.scale, "rows": agg, "effects": diffs},
  )
  return 0


if __name__ == "__main__":
  sys.exit(main())
