"""``report.md`` and the plots of a training run.

* ``psd.png``: Welch PSD of the executed actions' first differences per executor (the paper's
  spectrum figure, Fig. smoothness_spectrum), on the held-out evaluation episodes.
* ``trace.png``: one joint's executed action over one evaluation episode for ChunkFlow and for
  ``none (O=0)``, with the chunk seams (query times) marked (the paper's teaser figure).
"""

from __future__ import annotations

import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


from cfjax import bc as bc_lib  # noqa: E402
from cfjax import fileio  # noqa: E402
from cfjax import provenance as provenance_lib  # noqa: E402
from cfjax import spectra  # noqa: E402
from cfjax import tables  # noqa: E402
from cfjax import run_folder


def machine_description() -> str:
  """The device and host of this process (:func:`cfjax.provenance.device_description`)."""
  return provenance_lib.device_description()


def plot_psd(trajectories: dict, path: pathlib.Path, control_hz: float) -> None:
  fig, ax = plt.subplots(figsize=(6, 4))
  for name, traj in trajectories.items():
    actions, valid = np.asarray(traj.actions), np.asarray(traj.valid)
    try:
      freqs, power = spectra.psd(actions, control_hz, order=1, mask=valid)
    except ValueError:
      continue
    ax.semilogy(freqs[1:], power[1:], label=name)
  ax.axvspan(control_hz / 4, control_hz / 2, color="0.9", zorder=0, label="HF band (f ≥ f_N/2)")
  ax.set_xlabel("frequency (Hz)")
  ax.set_ylabel("PSD of Δã (units²/Hz)")
  ax.set_title("Spectrum of executed action differences")
  ax.legend(fontsize=7)
  fig.tight_layout()
  fig.savefig(path, dpi=120)
  plt.close(fig)


def plot_trace(
  trajectories: dict,
  path: pathlib.Path,
  control_hz: float,
  joint: int = 0,
  names=("chunkflow", "none"),
) -> None:
  names = [n for n in names if n in trajectories]
  # The episode that runs longest under every shown executor (the most to look at).
  shortest = np.min([np.asarray(trajectories[n].valid).sum(1) for n in names], axis=0)
  episode = int(np.argmax(shortest))
  fig, axes = plt.subplots(len(names), 1, figsize=(7, 2.4 * len(names)), sharex=True, squeeze=False)
  for ax, name in zip(axes[:, 0], names):
    traj = trajectories[name]
    valid = np.asarray(traj.valid[episode]) > 0
    steps = int(valid.sum())
    t = np.arange(steps) / control_hz
    ax.plot(t, np.asarray(traj.actions[episode, :steps, joint]), lw=1.5, label="executed ã")
    period = traj.query_period
    for k in range(1, (steps + period - 1) // period):
      ax.axvline(k * period / control_hz, color="0.8", lw=0.6, zorder=0)
    label = "none (O=0)" if name == "none" else name
    ax.set_title(f"{label}: joint {joint}, episode {episode} (grey lines: chunk seams)", fontsize=9)
    ax.set_ylabel("action")
  axes[-1, 0].set_xlabel("time (s)")
  fig.tight_layout()
  fig.savefig(path, dpi=120)
  plt.close(fig)


_BLEND_SOURCE = {"raw": "raw chunk (the paper's equation)", "plan": "plan"}


# Row entries report.md leaves out: counts, the return (the sparse reward: equal to success)
# final/success (the latched success again) and final/completed (Avg. Len again).
_NOT_SHOWN = ("mean_return", "final/success", "final/completed", "num_episodes")


def _rows(final_eval, bc_eval, field: str) -> dict:
  """``{report row: {metric: value}}`` of one EvalResult field (table, ci95, ...)."""
  rows = {("none (O=0)" if k == "none" else k): v for k, v in getattr(final_eval, field).items()}
  rows.update({f"BC only, {k}": v for k, v in getattr(bc_eval, field).items()})
  return {
    row: {k: v for k, v in metrics.items() if k not in _NOT_SHOWN} for row, metrics in rows.items()
  }


def _fit_lines(bc_fit: dict) -> list[str]:
  """report.md's BC-fit table: normalised MAE per action dimension and their mean."""
  dims = sorted(
    (int(k.rsplit("/", 1)[1]) for k in bc_fit if k.startswith("bc/mae/")),
  )
  head = "| | " + " | ".join(f"a{a}" for a in dims) + " | mean |"
  cells = " | ".join(f"{bc_fit[f'bc/mae/{a}']:.3f}" for a in dims)
  return [
    f"BC fit: mean absolute error of the BC policy's chunk means on {bc_lib.FIT_WINDOWS} "
    "demonstration windows with clean histories, in normalised action units (per action "
    "dimension, each in units of its demonstration std).",
    "",
    head,
    "|---|" + "---:|" * (len(dims) + 1),
    f"| MAE | {cells} | {bc_fit['bc/mae']:.3f} |",
    "",
  ]


def write_report(
  run_dir: pathlib.Path,
  config,
  env,
  final_eval,
  bc_eval,
  elapsed_s: float,
  provenance: dict | None = None,
  stage_seconds: dict | None = None,
  bc_fit: dict | None = None,
):
  """Writes ``report.md`` (+ plots) and ``results.json``; returns the report's path.

  Every cell is the mean over the held-out episodes ± the half-width of its 95% confidence
  interval (Student t); ``n`` is the episodes per row. ``provenance`` (a
  :func:`cfjax.provenance.describe` record) names the code, device and versions;
  ``stage_seconds`` the wall time of each stage of this start (compile included); ``bc_fit``
  the BC params' fit (:func:`cfjax.bc.fit_errors`: ``bc/mae`` and ``bc/mae/<a>``).
  """
  folder = run_folder.RunFolder(run_dir)
  control_hz = float(getattr(env, "control_hz", 10.0))
  trajectories = getattr(final_eval, "trajectories", None) or {}
  if trajectories:
    plot_psd(trajectories, folder.psd, control_hz)
    plot_trace(trajectories, folder.trace, control_hz)
  rows, ci95 = _rows(final_eval, bc_eval, "table"), _rows(final_eval, bc_eval, "ci95")
  episodes = sorted({int(row.get("num_episodes", 0)) for row in final_eval.table.values()})
  record = provenance or {"device": machine_description()}
  lines = [
    f"# cfjax run: {config.env}, preset {config.preset}, seed {config.seed}",
    "",
    f"Machine: {record.get('device')}. Wall time {elapsed_s / 60:.1f} min"
    + (
      " (" + ", ".join(f"{k} {v:.0f} s" for k, v in stage_seconds.items()) + ", compile included)"
      if stage_seconds
      else ""
    )
    + ".",
    f"Chunk geometry L={config.chunk_len}, O={config.overlap}, d={config.delay}, "
    f"p={config.history_len}; blending against the previous "
    f"{_BLEND_SOURCE.get(config.blend_against, config.blend_against)}.",
    f"Evaluation: n = {', '.join(map(str, episodes))} held-out episodes per executor (reset "
    f"seed {config.seed} + offset), the same resets for every row; each cell is the mean "
    "over the episodes ± the half-width of its 95% confidence interval (Student t; for "
    "Success on the 0/1 outcomes). This is one training seed: across seeds see "
    "experiments/seeds.py. Metrics per cfjax.metrics v1 (Bratio = Bjump / mean ||ã||; "
    "Bratio_step = the released code's normalisation).",
    "",
    tables.to_markdown(rows, spread=ci95),
    "",
  ]
  if bc_fit:
    lines += _fit_lines(bc_fit)
  if trajectories:
    lines += [
      f"![PSD of action differences]({folder.psd.name})",
      "",
      f"![joint trace]({folder.trace.name})",
      "",
    ]
  lines += [
    "Command: `python -m cfjax.train "
    + " ".join(
      f"--{k.replace('_', '-')}={v}"
      for k, v in config.to_dict().items()
      if k in ("env", "preset", "seed")
    )
    + "` (the whole config: config.json)",
    "",
  ]
  if provenance is not None:
    lines += [provenance_lib.markdown(provenance), ""]
  path = folder.report
  fileio.write_text_atomic(path, "\n".join(lines))
  fileio.write_json_atomic(
    folder.results,
    {
      "final": final_eval.table,
      "bc": bc_eval.table,
      "final_ci95": final_eval.ci95,
      "bc_ci95": bc_eval.ci95,
      "final_sem": final_eval.spread,
      "bc_sem": bc_eval.spread,
      "elapsed_s": elapsed_s,
      "stage_seconds": stage_seconds or {},
      "bc_fit": bc_fit or {},
      "machine": record.get("device"),
      "provenance": provenance,
      "config": config.to_dict(),  # what these results are of (a resume compares it)
    },
  )
  return path
