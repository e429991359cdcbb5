"""Where each BC likelihood fits the demonstrations: the error binned by the expert's precision.

A mean absolute error averaged over every step and dimension (``bc/mae``) weighs the long,
loose phases of an episode (transport) like the short, precise ones (grasp, insertion). The
Gaussian NLL instead weights each entry by its learned precision 1/σ²; the squared error and
β-NLL at β = 1 weight all entries alike. This measures the difference: for runs of one seed
(the same demonstrations), on the same demonstration windows with clean histories, each run's
normalised absolute error ``|μ - y| / scale`` binned by the quantiles of a reference run's σ
(by default the first run: an NLL policy's estimate of how precise the expert is at that step
and dimension). Each row also gives the bin's share of the entries and its mean reference σ.

  python -m experiments.fit_by_precision runs/bc/nll/s0 runs/bc/mse/s0 runs/bc/beta1/s0
  python -m experiments.fit_by_precision "runs/bc/nll/s{seed}" "runs/bc/mse/s{seed}" \\
      --seeds 0,1,2,3,4

With ``--seeds`` each run argument is a template with ``{seed}``: the table is computed per
seed (each seed's own reference) and every cell is the mean ± 95% CI over the seeds.

Prints a Markdown table and writes ``OUT.{json,md}`` naming the machine.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

from experiments import common


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(
    prog="python -m experiments.fit_by_precision", description=__doc__.split("\n")[0]
  )
  parser.add_argument(
    "runs", nargs="+", help="BC run folders of one seed (bc_final); the first is the reference"
  )
  parser.add_argument("--windows", type=int, default=4096, help="demonstration windows")
  parser.add_argument("--bins", type=int, default=4, help="quantile bins of the reference σ")
  parser.add_argument("--seed", type=int, default=0, help="the windows' sampling key")
  parser.add_argument(
    "--seeds", default="", help="comma-separated seeds filling each run's {seed} (see above)"
  )
  parser.add_argument("--out", default="runs/fit_by_precision", help="OUT.json / OUT.md")
  return parser


def chunk_errors(run_dir: pathlib.Path, windows: int, seed: int):
  """``(|μ - y| / scale, σ / scale, mask)`` of ``run_dir``'s bc_final policy on ``windows``
  demonstration windows (clean histories): ``[N, L, A]``, ``[N, L, A]``, ``[N, L]`` numpy. A
  flow head's deterministic chunk stands in for μ, and its σ is None."""
  import jax  # pylint: disable=import-outside-toplevel
  import numpy as np  # pylint: disable=import-outside-toplevel

  from cfjax import bc as bc_lib  # pylint: disable=import-outside-toplevel
  from cfjax import data as data_lib  # pylint: disable=import-outside-toplevel
  from cfjax import finished_runs  # pylint: disable=import-outside-toplevel

  config, _, demos, policy, _, params = finished_runs.restore_finished(run_dir, "bc_final")
  batch = data_lib.sample_chunk_pairs(
    jax.random.PRNGKey(seed), demos.as_jax(), config.spec, policy.config.p, windows
  )
  chunks = jax.jit(bc_lib.clean_window_chunks, static_argnums=0)
  mean, log_std, target = chunks(policy, params, batch)
  err = np.abs(np.asarray(mean) - np.asarray(target))
  sigma = None if log_std is None else np.exp(np.asarray(log_std))  # a flow head has no σ
  return err, sigma, np.asarray(batch.target_mask[:, 1]) > 0


def binned(errors: dict, reference_sigma, mask, bins: int) -> dict:
  """``{run: [MAE of each σ bin]}`` plus ``"share"`` and ``"sigma"`` per bin: the entries
  (valid steps × dimensions) split at the quantiles of ``reference_sigma``."""
  import numpy as np  # pylint: disable=import-outside-toplevel

  valid = np.broadcast_to(mask[..., None], reference_sigma.shape)
  sigma = reference_sigma[valid]
  edges = np.quantile(sigma, np.linspace(0.0, 1.0, bins + 1))
  which = np.clip(np.searchsorted(edges, sigma, side="right") - 1, 0, bins - 1)
  out = {
    "share": [float(np.mean(which == b)) for b in range(bins)],
    "sigma": [float(sigma[which == b].mean()) for b in range(bins)],
  }
  for run, err in errors.items():
    e = err[valid]
    out[run] = [float(e[which == b].mean()) for b in range(bins)] + [float(e.mean())]
  return out


def seed_table(templates: list[str], seed: int | None, windows: int, bins: int, key: int) -> dict:
  """:func:`binned` of one seed's runs (``templates`` with ``{seed}`` filled; the first run is
  the reference), keyed by template."""
  errors, reference = {}, None
  for template in templates:
    run = pathlib.Path(template if seed is None else template.format(seed=seed))
    err, sigma, mask = chunk_errors(run, windows, key)
    errors[template] = err
    if reference is None:
      if sigma is None:
        raise ValueError(f"the reference run {run} must have a Gaussian head (its σ bins)")
      reference = (sigma, mask)
  return binned(errors, reference[0], reference[1], bins)


def over_seeds(tables: list[dict]) -> dict:
  """Each cell of per-seed :func:`binned` tables as :func:`experiments.common.summary` over
  the seeds (mean, ci95, ...)."""
  return {
    key: [common.summary([t[key][i] for t in tables]) for i in range(len(tables[0][key]))]
    for key in tables[0]
  }


def markdown(table: dict, runs: list[str], bins: int) -> str:
  """:func:`over_seeds`' table as Markdown (mean ± 95% CI; the mean alone for one seed)."""
  head = "| run | " + " | ".join(f"σ bin {b + 1}" for b in range(bins)) + " | all |"
  lines = [head, "|---|" + "---:|" * (bins + 1)]
  sigma = " | ".join(common.format_ci(c, 3) for c in table["sigma"])
  lines.append(f"| reference σ (mean) | {sigma} | |")
  for run in runs:
    lines.append(f"| {run} | " + " | ".join(common.format_ci(c, 4) for c in table[run]) + " |")
  return "\n".join(lines)


def main(argv=None) -> int:
  parser = build_parser()
  args = parser.parse_args(argv)
  if args.windows < 1 or args.bins < 1:
    parser.error(f"--windows and --bins must be >= 1, got {args.windows}, {args.bins}")
  try:
    seeds = common.template_seeds(args.seeds, args.runs)
  except ValueError as e:
    parser.error(str(e))
  per_seed = [seed_table(args.runs, s, args.windows, args.bins, args.seed) for s in seeds]
  table = over_seeds(per_seed)
  body = [
    markdown(table, list(args.runs), args.bins),
    "",
    f"{args.windows} demonstration windows with clean histories; entries (valid steps × "
    f"action dimensions) binned at the quantiles of {args.runs[0]}'s σ (bin 1: the most "
    "precise); each cell the mean |μ - y| / scale of the bin"
    + (f", mean ± 95% CI over seeds {seeds}." if args.seeds else " (one seed)."),
  ]
  common.publish(
    args.out,
    "experiments.fit_by_precision",
    argv,
    "BC fit binned by the expert's precision (normalised MAE per entry)",
    body,
    {"table": table, "per_seed": per_seed, "args": vars(args)},
  )
  return 0


if __name__ == "__main__":
  sys.exit(main())
