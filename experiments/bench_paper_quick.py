"""Wall time of every ``python -m experiments.paper TABLE --quick``, each from an empty folder.

The paper-tables issue asks that ``--quick`` run any table end to end at smoke sizes in a few
minutes on a 2-core CPU. This times each table as a new user would run it: a fresh output
folder (so the table trains its own smoke base runs and variants), a fresh JAX compilation
cache inside it, one ``python -m experiments.paper`` subprocess per table. Prints a Markdown
table and writes ``OUT/bench_paper_quick.{json,md}`` naming the machine.

  python -m experiments.bench_paper_quick                       # every table
  python -m experiments.bench_paper_quick --tables main,hyper --out runs/bench
"""

from __future__ import annotations

import argparse
import pathlib
import subprocess
import sys
import tempfile
import time

from experiments import common, paper


def _parse_tables(text: str) -> list[str]:
  tables = [t.strip() for t in text.split(",") if t.strip()]
  bad = [t for t in tables if t not in paper.TABLES]
  if not tables or bad:
    raise argparse.ArgumentTypeError(
      f"--tables takes a comma-separated subset of {','.join(paper.TABLES)}, got {text!r}"
    )
  return tables


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(
    prog="python -m experiments.bench_paper_quick", description=__doc__.split("\n")[0]
  )
  parser.add_argument("--tables", type=_parse_tables, default=list(paper.TABLES))
  parser.add_argument("--out", default="runs/bench", help="where the JSON and Markdown go")
  parser.add_argument("--keep", action="store_true", help="keep each table's run folders")
  return parser


def time_table(table: str, folder: pathlib.Path) -> dict:
  """Runs one quick table in ``folder`` (a subprocess, a cold cache); its wall time and rc."""
  cmd = [sys.executable, "-m", "experiments.paper", table, "--quick", f"--out={folder}"]
  start = time.perf_counter()
  proc = subprocess.run(cmd, capture_output=True, text=True, check=False)  # noqa: S603
  wall = time.perf_counter() - start
  return {
    "table": table,
    "wall_s": round(wall, 1),
    "rc": proc.returncode,
    "tail": (proc.stdout + proc.stderr)[-2000:] if proc.returncode else "",
  }


def markdown(rows: list[dict]) -> str:
  lines = ["| table | wall (s) | rc |", "|---|---:|---:|"]
  lines += [f"| {r['table']} | {r['wall_s']:.0f} | {r['rc']} |" for r in rows]
  return "\n".join(lines)


def main(argv=None) -> int:
  args = build_parser().parse_args(argv)
  out = pathlib.Path(args.out).absolute()
  rows = []
  with tempfile.TemporaryDirectory(prefix="paper-quick-") as tmp:
    root = out if args.keep else pathlib.Path(tmp)
    for table in args.tables:
      row = time_table(table, root / f"quick-{table}")
      print(f"[bench] {table}: {row['wall_s']:.0f} s rc={row['rc']}", flush=True)
      if row["rc"]:
        print(row["tail"], flush=True)
      rows.append(row)
  common.publish(
    out / "bench_paper_quick",
    "experiments.bench_paper_quick",
    argv,
    "`python -m experiments.paper TABLE --quick`, each from an empty folder",
    [markdown(rows), "", "One run per table (a cold compilation cache each time)."],
    {"rows": rows, "machine": common.machine_info()},
  )
  return int(any(r["rc"] for r in rows))


if __name__ == "__main__":
  sys.exit(main())
