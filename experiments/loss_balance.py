"""How much of the BC gradient each term of ``L_sup`` + prior carries, at a run's checkpoint.

``L = L_BC + λ_TV·TV + λ_D2·curv + λ_B·seam + λ_prior·‖θ‖₁`` (docs/design.md §2) is linear in the
four weights, so each term's parameter gradient is ``∇L(only that weight on) − ∇L(all off)``
at the same params, batch and history-corruption key (the BC term alone is ``∇L(all off)``).
The subtraction runs in float64, so it is exact to far below the terms' sizes.

For every run and each likelihood in ``--bc-loss`` (the run's own, and e.g. ``mse``), at the
run's BC checkpoint and (``--at-init``) at freshly initialised params: the global norm of each
term's gradient, its ratio to the BC term's, and the cosine between the BC term's gradient and
the sum of the others. A ratio of 1e-4 means that term moves the params 1e-4 as far as the
likelihood does (Adam normalises the summed gradient, not each term). Scheduled sampling's
EMA actor is taken to be the params themselves (the checkpoint keeps only the params).
Prints a Markdown table and writes ``OUT.{json,md}`` naming the machine.

  python -m experiments.loss_balance runs/paper-bc/base/s0 --bc-loss nll,mse --at-init
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import pathlib
import sys

from experiments import common

TERMS = ("tv", "d2", "seam", "prior")


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(
    prog="python -m experiments.loss_balance", description=__doc__.split("\n")[0]
  )
  parser.add_argument("runs", nargs="+", help="run folders with a bc_final checkpoint")
  parser.add_argument(
    "--bc-loss",
    default="",
    help="likelihoods, comma-separated (nll, mse, beta_nll); default: each run's own",
  )
  parser.add_argument(
    "--bc-beta", type=float, default=None, help="β of beta_nll (default: each run's own)"
  )
  parser.add_argument("--batches", type=int, default=4, help="batches averaged per cell")
  parser.add_argument("--seed", type=int, default=0, help="batch and corruption keys")
  parser.add_argument("--at-init", action="store_true", help="also at initialised params")
  parser.add_argument("--out", default="runs/loss_balance", help="OUT.json / OUT.md")
  return parser


def _weights(bc_config, on: str | None):
  """``bc_config`` with every weight off but ``on``'s (kept at its value); None: all off."""

  def weight(term, value):
    return value if term == on else 0.0

  loss = bc_config.loss
  loss = dataclasses.replace(
    loss,
    lambda_tv=weight("tv", loss.lambda_tv),
    lambda_d2=weight("d2", loss.lambda_d2),
    lambda_b=weight("seam", loss.lambda_b),
  )
  return dataclasses.replace(
    bc_config, loss=loss, lambda_prior=weight("prior", bc_config.lambda_prior)
  )


@functools.cache
def _bc_grad():
  """Jitted ``(params, batch, key, step, *, policy, spec, config) -> ∇ bc_loss``, built once, so
  each (policy, spec, weights) compiles once for all batches, runs and params points."""
  import jax  # pylint: disable=import-outside-toplevel

  from cfjax import bc as bc_lib  # pylint: disable=import-outside-toplevel

  def loss(params, batch, key, step, *, policy, spec, config):
    return bc_lib.bc_loss(
      params, params, batch, key, step, policy=policy, spec=spec, config=config
    )[0]

  return jax.jit(jax.grad(loss), static_argnames=("policy", "spec", "config"))


def term_gradients(policy, spec, bc_config, params, batch, key, step: int) -> dict:
  """Global gradient norms of each term, float64 (``{"bc": ‖g‖, "tv": ..., "cos": ...}``)."""
  import jax  # pylint: disable=import-outside-toplevel
  import jax.numpy as jnp  # pylint: disable=import-outside-toplevel
  import optax  # pylint: disable=import-outside-toplevel

  def grad(config):
    return _bc_grad()(params, batch, key, step, policy=policy, spec=spec, config=config)

  g_bc = grad(_weights(bc_config, None))
  out = {"bc": float(optax.tree.norm(g_bc))}
  rest = jax.tree_util.tree_map(jnp.zeros_like, g_bc)
  for term in TERMS:
    g = jax.tree_util.tree_map(jnp.subtract, grad(_weights(bc_config, term)), g_bc)
    out[term] = float(optax.tree.norm(g))
    rest = jax.tree_util.tree_map(jnp.add, rest, g)
  dot = sum(float(jnp.vdot(a, b)) for a, b in zip(jax.tree.leaves(g_bc), jax.tree.leaves(rest)))
  out["cos"] = dot / max(out["bc"] * float(optax.tree.norm(rest)), 1e-300)
  return out


def as_float64(tree):
  """``tree`` with its floating leaves as float64 numpy arrays (call under ``enable_x64``)."""
  import jax  # pylint: disable=import-outside-toplevel
  import numpy as np  # pylint: disable=import-outside-toplevel

  def cast(x):
    x = np.asarray(x)
    return x.astype(np.float64) if np.issubdtype(x.dtype, np.floating) else x

  return jax.tree_util.tree_map(cast, tree)


def measure(
  run_dir: pathlib.Path,
  kinds: list[str],
  batches: int,
  seed: int,
  at_init: bool,
  beta: float | None = None,
):
  """One row per (likelihood, params point) of ``run_dir``: mean norms and ratios."""
  import jax  # pylint: disable=import-outside-toplevel
  import numpy as np  # pylint: disable=import-outside-toplevel

  from cfjax import config as config_lib  # pylint: disable=import-outside-toplevel
  from cfjax import data as data_lib  # pylint: disable=import-outside-toplevel
  from cfjax import finished_runs  # pylint: disable=import-outside-toplevel

  config, _, demos, policy, _, params = finished_runs.restore_finished(run_dir, "bc_final")
  base = config_lib.bc_config(config)
  rows = []
  with jax.enable_x64(True):
    points = {"checkpoint": as_float64(params)}
    if at_init:
      points["init"] = as_float64(policy.init(jax.random.PRNGKey(seed)))
    demos64 = as_float64(demos.as_jax())
    for kind in kinds or [base.loss.bc_kind]:
      loss = dataclasses.replace(
        base.loss, bc_kind=kind, bc_beta=base.loss.bc_beta if beta is None else beta
      )
      bc_config = dataclasses.replace(base, loss=loss)
      for point, p in points.items():
        step = config.bc_steps if point == "checkpoint" else 0  # the α of scheduled sampling
        per = []
        for i in range(batches):
          key_batch, key_hist = jax.random.split(jax.random.PRNGKey(seed * 1000 + i))
          batch = data_lib.sample_chunk_pairs(
            key_batch, demos64, config.spec, policy.config.p, bc_config.batch_size
          )
          per.append(term_gradients(policy, config.spec, bc_config, p, batch, key_hist, step))
        mean = {k: float(np.mean([g[k] for g in per])) for k in per[0]}
        ratio = {f"{t}/bc": float(np.mean([g[t] / g["bc"] for g in per])) for t in TERMS}
        name = f"{kind} (β={loss.bc_beta:g})" if kind == "beta_nll" else kind
        rows.append({"run": str(run_dir), "bc_loss": name, "params": point, **mean, **ratio})
  return rows


def markdown(rows: list[dict]) -> str:
  head = (
    "| run | likelihood | params | ‖∇L_BC‖ | TV / BC | curv / BC | seam / BC | prior / BC | cos |"
  )
  lines = [head, "|---|---|---|---:|---:|---:|---:|---:|---:|"]
  for r in rows:
    ratios = " | ".join(f"{r[f'{t}/bc']:.1e}" for t in TERMS)
    cells = f"{r['run']} | {r['bc_loss']} | {r['params']} | {r['bc']:.3g} | {ratios}"
    lines.append(f"| {cells} | {r['cos']:+.2f} |")
  return "\n".join(lines)


def main(argv=None) -> int:
  parser = build_parser()
  args = parser.parse_args(argv)
  kinds = [k for k in args.bc_loss.split(",") if k]
  from cfjax import losses  # pylint: disable=import-outside-toplevel

  bad = [k for k in kinds if k not in losses.BC_KINDS]
  if bad:
    parser.error(f"--bc-loss: unknown {bad}; choose from {list(losses.BC_KINDS)}")
  if args.batches < 1:
    parser.error(f"--batches must be >= 1, got {args.batches}")
  if args.bc_beta is not None and not 0.0 <= args.bc_beta <= 1.0:
    parser.error(f"--bc-beta must be in [0, 1], got {args.bc_beta}")
  rows = []
  for run in args.runs:
    rows += measure(pathlib.Path(run), kinds, args.batches, args.seed, args.at_init, args.bc_beta)
  body = [
    markdown(rows),
    "",
    f"Mean over {args.batches} batches of each run's BC batch size; 'X / BC' is ‖∇(X term)‖ /"
    " ‖∇L_BC‖ at the run's weights; cos is between ∇L_BC and the other terms' sum.",
  ]
  common.publish(
    args.out,
    "experiments.loss_balance",
    argv,
    "Each term's share of the BC gradient (global norms, float64)",
    body,
    {"rows": rows, "args": vars(args)},
  )
  return 0


if __name__ == "__main__":
  sys.exit(main())
