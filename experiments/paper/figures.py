"""The figures and the seam bound, read from the ``hyper`` runs: ``spectrum``, ``pareto`` and
``seam_theory``."""

from __future__ import annotations

import math
import pathlib

import numpy as np

from experiments import common
from experiments.paper.trained_tables import _hyper_variants
from experiments.paper.base import (
  Ctx,
  Variants,
  _cached_eval,
  _final_rows,
  _variants,
  _write,
  aggregate,
  markdown_table,
  train_runs,
)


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
