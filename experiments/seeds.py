"""The whole pipeline (demos -> BC -> AWAC -> evaluation) over several seeds, and one table.

Each (configuration, seed) is a ``python -m cfjax.train`` run folder ``OUT/<config>/s<seed>``;
a finished one (``results.json``) is reused, a started one is resumed (``--resume``), so a
killed sweep continues where it stopped. The table gives, for every configuration, stage and
executor, the mean ± 95% CI across seeds (Student t, n - 1 degrees of freedom) of each metric,
keeps each seed's row, and compares configurations (and executors within one) by the paired
difference over seeds (same seed = same demonstrations and held-out resets):

  python -m experiments.seeds --seeds 0,1,2 --config "project:" \\
      --config "paper:history-len=4 blend-against=raw" --out runs/seeds

Configuration syntax: ``name:flag=value flag=value`` (``cfjax.train`` flags without ``--``);
``--flags`` are given to every configuration (e.g. ``"env=arm_insert preset=cpu"``).
``--jobs N`` runs N runs at once as separate processes (``--cores-per-job K`` pins each to K
cores with ``taskset``, for a many-core host). Writes ``OUT/seeds.md`` and ``OUT/seeds.json``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import shlex
import shutil
import subprocess
import sys
import time
from typing import Callable


from cfjax import run_folder, tables
from experiments import common

# (metric key, +1 higher is better / -1 lower is better) shown in the tables.
METRICS = (
  ("success", +1),
  ("avg_len", +1),  # a chained env's (arm_chain's) Avg. Len and at-least-k rates
  *((f"len>={k}", +1) for k in range(1, 6)),
  ("msd1", -1),
  ("msd2", -1),
  ("msd3", -1),
  ("bjump", -1),
  ("hf_ratio", -1),
  ("hf_ratio_delta", -1),
  ("tv_l1", -1),
  ("seam_step_ratio", -1),
)
# Executor pairs compared within a configuration (paired over seeds).
WITHIN = (
  ("chunkflow", "temporal_ensemble"),
  ("chunkflow", "temporal_ensemble_stride"),
  ("chunkflow", "none"),
  ("chunkflow", "latest"),
)


def run_command(folder: pathlib.Path, seed: int, flags: list[str]) -> list[str]:
  """The ``cfjax.train`` command of one run (``--resume`` once its folder holds a config)."""
  cmd = [sys.executable, "-m", "cfjax.train", f"--out={folder}", f"--seed={seed}", *flags]
  if run_folder.RunFolder(folder).has_run:
    cmd.append("--resume")
  return cmd


def run_all(
  out: pathlib.Path,
  configs: dict[str, list[str]],
  seeds: list[int],
  base: list[str],
  jobs: int,
  cores_per_job: int,
  seed_flags: Callable[[int, pathlib.Path], list[str]] | None = None,
) -> dict[tuple[str, int], int]:
  """Runs every unfinished (config, seed); returns ``{(config, seed): exit code}``.
  ``seed_flags(seed, folder)``: more flags for one run (after ``base`` and the config's)."""
  # Seed-major order: a sweep cut short still has every configuration on its first seeds.
  queue = [(name, seed, configs[name]) for seed in seeds for name in configs]
  return run_queue(out, queue, base, jobs, cores_per_job, seed_flags)


def run_queue(
  out: pathlib.Path,
  queue: list[tuple[str, int, list[str]]],
  base: list[str],
  jobs: int,
  cores_per_job: int,
  seed_flags: Callable[[int, pathlib.Path], list[str]] | None = None,
) -> dict[tuple[str, int], int]:
  """Runs each unfinished ``(name, seed, flags)`` of ``queue`` in its order, ``jobs`` at a time
  (``cores_per_job`` > 0: each pinned to its own cores), in ``out/<name>/s<seed>``; returns
  ``{(name, seed): exit code}``. ``name`` may hold ``/`` (``"hyper/lambda_b-0.02"``)."""
  todo = [
    item for item in queue if not run_folder.RunFolder(out / item[0] / f"s{item[1]}").is_finished
  ]
  codes: dict[tuple[str, int], int] = {}
  running: list[tuple[tuple[str, int], subprocess.Popen, object, int]] = []
  free_slots = list(range(jobs))
  taskset = shutil.which("taskset") if cores_per_job > 0 else None
  while todo or running:
    while todo and free_slots:
      name, seed, flags = todo.pop(0)
      slot = free_slots.pop(0)
      folder = out / name / f"s{seed}"
      folder.parent.mkdir(parents=True, exist_ok=True)
      more = [] if seed_flags is None else seed_flags(seed, folder)
      cmd = run_command(folder, seed, base + flags + more)
      if taskset:
        first = slot * cores_per_job
        cmd = [taskset, "-c", f"{first}-{first + cores_per_job - 1}", *cmd]
      log = open(out / f"{name}-s{seed}.log", "a", encoding="utf-8")  # noqa: SIM115
      log.write(f"$ {shlex.join(cmd)}\n")
      log.flush()
      print(f"[seeds] start {name} seed {seed}: {shlex.join(cmd)}", flush=True)
      proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)  # noqa: S603
      running.append(((name, seed), proc, log, slot))
    time.sleep(1.0)
    for item in list(running):
      key, proc, log, slot = item
      if proc.poll() is None:
        continue
      log.close()
      codes[key] = proc.returncode
      print(f"[seeds] {key[0]} seed {key[1]} exited {proc.returncode}", flush=True)
      running.remove(item)
      free_slots.append(slot)
  return codes


def load_results(out: pathlib.Path, configs, seeds) -> dict:
  """``{config: {seed: results.json}}`` of the finished runs."""
  found = {}
  for name in configs:
    for seed in seeds:
      path = run_folder.RunFolder(out / name / f"s{seed}").results
      if path.is_file():
        found.setdefault(name, {})[seed] = json.loads(path.read_text(encoding="utf-8"))
  return found


def rows_of(result: dict) -> dict[str, dict[str, float]]:
  """``{row: {metric: value}}`` of one run: ``BC, chunkflow`` and each final executor
  (``AWAC, <executor>``; ``BC, <executor>`` for a run with ``--awac-iters=0``, whose final
  policy is the BC one)."""
  bc_only = result.get("config", {}).get("awac_iters") == 0
  rows = {f"BC, {k}": v for k, v in result["bc"].items()}
  rows.update({f"{'BC' if bc_only else 'AWAC'}, {k}": v for k, v in result["final"].items()})
  return rows


def aggregate(results: dict) -> dict:
  """Mean, CI and per-seed values of every (config, row, metric); paired comparisons."""
  table: dict = {}
  for name, by_seed in results.items():
    per_row: dict = {}
    for seed, result in sorted(by_seed.items()):
      for row, metrics in rows_of(result).items():
        for key, _ in METRICS:
          if key in metrics:
            per_row.setdefault(row, {}).setdefault(key, {})[seed] = float(metrics[key])
    table[name] = {
      row: {
        key: {"per_seed": vals, **common.summary(list(vals.values()))}
        for key, vals in metrics.items()
      }
      for row, metrics in per_row.items()
    }
    table[name]["_elapsed_s"] = {s: r.get("elapsed_s") for s, r in sorted(by_seed.items())}
  return table


def comparisons(table: dict, configs: list[str]) -> dict:
  """Configuration pairs per row, and executor pairs (:data:`WITHIN`) per configuration."""
  out: dict = {"configs": {}, "executors": {}}
  for i, first in enumerate(configs):
    for second in configs[i + 1 :]:
      if first not in table or second not in table:
        continue
      for row in table[first]:
        if row.startswith("_") or row not in table[second]:
          continue
        for key, sense in METRICS:
          if key in table[first][row] and key in table[second][row]:
            out["configs"].setdefault(f"{first} vs {second}", {}).setdefault(row, {})[key] = (
              common.paired_difference(
                table[first][row][key]["per_seed"], table[second][row][key]["per_seed"], sense
              )
            )
  for name, rows in table.items():
    for left, right in WITHIN:
      a, b = rows.get(f"AWAC, {left}"), rows.get(f"AWAC, {right}")
      if a is None or b is None:
        continue
      out["executors"].setdefault(name, {})[f"{left} vs {right}"] = {
        key: common.paired_difference(a[key]["per_seed"], b[key]["per_seed"], sense)
        for key, sense in METRICS
        if key in a and key in b
      }
  return out


def markdown(table: dict, comp: dict, seeds: list[int], command: str, machines: set) -> str:
  """The seeds table: per configuration mean ± 95% CI, each seed's success, comparisons."""
  lines = [
    f"# Seeds: {', '.join(map(str, seeds))}",
    "",
    "Each cell: mean ± half-width of the 95% confidence interval across seeds "
    "(Student t, n - 1 degrees of freedom); each seed's own number is the mean over "
    "its held-out episodes (report.md of its run folder gives those CIs).",
    "",
  ]
  for name, rows in table.items():
    lines += [f"## {name}", ""]
    means = {
      row: {k: v["mean"] for k, v in metrics.items()}
      for row, metrics in rows.items()
      if not row.startswith("_")
    }
    spread = {
      row: {k: v["ci95"] for k, v in metrics.items()}
      for row, metrics in rows.items()
      if not row.startswith("_")
    }
    lines += [tables.to_markdown(means, spread=spread), ""]
    lines += [
      "Success per seed: "
      + "; ".join(
        f"{row} " + ", ".join(f"s{s} {v:.0%}" for s, v in metrics["success"]["per_seed"].items())
        for row, metrics in rows.items()
        if not row.startswith("_") and "success" in metrics
      ),
      "",
    ]
    elapsed = rows.get("_elapsed_s", {})
    if elapsed:
      lines += [
        "Wall time per seed: "
        + ", ".join(f"s{s} {v / 60:.1f} min" for s, v in elapsed.items() if v is not None),
        "",
      ]
  for title, section in (
    ("Configurations compared (paired over seeds: first - second)", comp["configs"]),
    ("Executors compared within a configuration (paired over seeds)", comp["executors"]),
  ):
    if not section:
      continue
    lines += [
      f"## {title}",
      "",
      "| pair | row | metric | difference (95% CI) | better |",
      "|---|---|---|---:|---|",
    ]
    for pair, rows in section.items():
      for row, metrics in rows.items():
        for key, res in metrics.items():
          # Configurations: the pair names them; executors: the row does (pair = config).
          names = (pair if " vs " in pair else row).split(" vs ")
          better = {"first": names[0], "second": names[-1]}.get(res["better"], res["better"])
          diff = common.format_ci({"mean": res["diff_mean"], "ci95": res["diff_ci95"]})
          lines.append(f"| {pair} | {row} | {key} | {diff} | {better} |")
    lines.append("")
  lines += [f"Command: `{command}`", "", "Machines: " + "; ".join(sorted(machines)), ""]
  return "\n".join(lines)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(
    prog="python -m experiments.seeds", description=__doc__.split("\n")[0]
  )
  parser.add_argument("--seeds", default="0,1,2")
  parser.add_argument(
    "--config",
    action="append",
    default=[],
    help="name:flag=value ... (repeat; default one 'default:' config)",
  )
  parser.add_argument("--flags", default="", help="cfjax.train flags for every configuration")
  parser.add_argument("--out", default="runs/seeds")
  parser.add_argument("--jobs", type=int, default=1)
  parser.add_argument("--cores-per-job", type=int, default=0)
  parser.add_argument(
    "--aggregate-only", action="store_true", help="only write the table from the finished runs"
  )
  args = parser.parse_args(argv)
  try:
    seeds = common.parse_seeds(args.seeds)
    configs = dict(common.parse_variant(c, "--config") for c in (args.config or ["default:"]))
  except ValueError as e:
    parser.error(str(e))
  if args.jobs < 1 or args.cores_per_job < 0:
    parser.error(
      f"--jobs must be >= 1 and --cores-per-job >= 0, got {args.jobs}, {args.cores_per_job}"
    )
  base = common.as_flags(args.flags)
  out = pathlib.Path(args.out).absolute()
  out.mkdir(parents=True, exist_ok=True)
  failed = {}
  if not args.aggregate_only:
    common.share_compilation_cache(out / ".jax_cache")  # the runs compile the same programs
    codes = run_all(out, configs, seeds, base, args.jobs, args.cores_per_job)
    failed = {k: c for k, c in codes.items() if c != 0}
  results = load_results(out, configs, seeds)
  if not results:
    print("no finished run to aggregate", file=sys.stderr)
    return 1
  table = aggregate(results)
  comp = comparisons(table, list(configs))
  machines = {
    r.get("machine") or "unknown" for by_seed in results.values() for r in by_seed.values()
  }
  command = common.command_line("experiments.seeds", argv)
  text = markdown(table, comp, seeds, command, machines)
  provenance = {
    f"{name}/s{seed}": r.get("provenance")
    for name, by_seed in results.items()
    for seed, r in by_seed.items()
  }
  common.write_outputs(
    out / "seeds",
    {
      "seeds": seeds,
      "configs": configs,
      "flags": base,
      "table": table,
      "comparisons": comp,
      "command": command,
      "machines": sorted(machines),
      "provenance": provenance,
    },
    text,
  )
  print(text)
  if failed:
    print(f"[seeds] failed runs: {failed} (their logs are in {out})", file=sys.stderr)
    return 1
  return 0


if __name__ == "__main__":
  sys.exit(main())
