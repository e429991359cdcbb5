"""experiments/: every script runs as ``python -m experiments.NAME`` from the repository root
with no path set-up, and the shared helpers (experiments.common) do what they say."""

from __future__ import annotations

import json
import math
import os
import pathlib
import re
import subprocess
import sys

import numpy as np
import pytest

from cfjax import config as config_lib
from experiments import common

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCRIPTS = sorted(
  p.stem for p in (ROOT / "experiments").glob("*.py") if p.stem not in ("__init__", "common")
)


def test_every_experiment_answers_help_from_the_repo_root():
  env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
  # One interpreter for all (a subprocess each would spend a minute importing jax).
  code = (
    "import runpy, sys\n"
    "for name in sys.argv[1:]:\n"
    "  sys.argv = [name, '--help']\n"
    "  try:\n"
    "    runpy.run_module('experiments.' + name, run_name='__main__')\n"
    "  except SystemExit as e:\n"
    "    assert e.code in (0, None), (name, e.code)\n"
    "  print('ok', name, flush=True)\n"
  )
  out = subprocess.run(
    [sys.executable, "-c", code, *SCRIPTS],
    cwd=ROOT,
    env=env,
    capture_output=True,
    text=True,
    timeout=600,
  )
  assert out.returncode == 0, out.stderr[-3000:]
  for name in SCRIPTS:
    assert f"ok {name}" in out.stdout
  assert len(SCRIPTS) >= 9


def test_parse_variant():
  assert common.parse_variant("p4:history-len=4 --blend-against=raw") == (
    "p4",
    ["--history-len=4", "--blend-against=raw"],
  )
  assert common.parse_variant("base:") == ("base", [])
  with pytest.raises(ValueError, match="must look like 'name:flag=value"):
    common.parse_variant("history-len=4")
  with pytest.raises(ValueError, match="needs a name of letters"):
    common.parse_variant("a/b:history-len=4", "--config")


def test_train_config_from_flags_and_on_top_of_a_base():
  fresh = common.train_config(["--preset=smoke", "--overlap=4"])
  assert fresh == config_lib.resolve("smoke", overlap=4)
  base = config_lib.resolve("smoke", seed=3, bc_steps=11)
  varied = common.train_config(["--beta-kl=1.0", "--normalize=false"], base=base)
  # Only the given flags replace the base's fields (not the preset's or defaults).
  assert (varied.beta_kl, varied.normalize, varied.seed, varied.bc_steps) == (1.0, False, 3, 11)


def test_parse_seeds_and_ints():
  assert common.parse_seeds("0, 1,2") == [0, 1, 2]
  assert common.parse_ints("1,256") == (1, 256)
  for bad in ("0,0", "", "a"):
    with pytest.raises(ValueError):
      common.parse_seeds(bad)
  with pytest.raises(ValueError, match="positive"):
    common.parse_ints("4,0")


def test_paired_difference_by_hand():
  # Diffs 1, 2, 3: mean 2, std 1, t_{0.975, 2} = 4.302653 -> half-width 4.302653 / sqrt(3).
  a, b = {0: 3.0, 1: 5.0, 2: 7.0}, {0: 2.0, 1: 3.0, 2: 4.0}
  res = common.paired_difference(a, b, +1)
  assert res["diff_mean"] == pytest.approx(2.0)
  assert res["diff_ci95"] == pytest.approx(4.302653 / math.sqrt(3), rel=1e-5)
  assert res["better"] == "no clear difference"  # 2 - 2.48 < 0
  # Seeds that would resolve it at this mean and std: t_{.975, n-1} / sqrt(n) < 2 first at
  # n = 4 (3.182 / 2 = 1.59; n = 3 gives 2.48).
  assert res["seeds_to_resolve"] == 4
  assert common.seeds_to_resolve(0.0, 1.0) == math.inf
  tight = common.paired_difference({0: 3.0, 1: 3.1, 2: 2.9}, {0: 1.0, 1: 1.0, 2: 1.0}, -1)
  assert tight["better"] == "second"  # a is higher, lower is better
  assert common.paired_difference({0: 1.0}, {0: 0.0}, +1)["better"] == "undetermined"
  assert common.paired_difference({0: 1.0, 5: 2.0}, {0: 0.0, 6: 1.0}, +1)["n"] == 1


def test_write_outputs_writes_both_files(tmp_path):
  path = common.write_outputs(
    tmp_path / "sub" / "table.json", {"rows": [1, 2], "per_seed": {0: 0.5, 2: 1.0}}, "# table\n"
  )
  assert path == tmp_path / "sub" / "table.json"
  assert (tmp_path / "sub" / "table.md").read_text() == "# table\n"
  record = json.loads(path.read_text())
  assert record["rows"] == [1, 2] and "device" in record["machine"]
  assert record["per_seed"] == {"0": 0.5, "2": 1.0}  # seeds as keys, as json.dumps writes them
  assert common.format_ci({"mean": 0.5, "ci95": float("nan")}) == "0.500"
  assert common.format_ci({"mean": 0.5, "ci95": 0.25}, 2) == "0.50 ± 0.25"


def test_paper_tables_run_end_to_end_in_quick_mode(tmp_path):
  # main (evaluation only) and rl (a training table) at smoke sizes in one command, from the
  # repository root, as a user runs them; rl reuses main's base run, and a second main reuses
  # everything.
  env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
  out = tmp_path / "paper"
  for table in ("main,rl", "main"):
    done = subprocess.run(
      [
        sys.executable,
        "-m",
        "experiments.paper",
        table,
        "--quick",
        "--seeds",
        "0",
        "--out",
        str(out),
      ],
      cwd=ROOT,
      env=env,
      capture_output=True,
      text=True,
      timeout=900,
    )
    assert done.returncode == 0, done.stderr[-3000:]
  main = json.loads((out / "main.json").read_text())
  from cfjax import executors

  assert list(main["rows"]) == list(executors.names(main_table=True))
  assert main["rows"]["chunkflow"]["success"]["n"] == 1
  text = (out / "main.md").read_text()
  assert "| savgol |" in text and "Command: `python -m experiments.paper main" in text
  assert "--quick: the quick preset" in text
  rl = json.loads((out / "rl.json").read_text())
  assert set(rl["rows"]) == {"BC only (no AWAC)", "AWAC (ours)", "AWAC w/o continuity & seam"}
  assert (out / "rl" / "AWAC_w_o_continuity___seam" / "s0" / "results.json").is_file()


def test_paper_tables_show_avg_len_for_a_chained_env():
  from experiments import paper  # pylint: disable=import-outside-toplevel

  # Two seeds of two executors: Avg. Len (seeds 4.0 and 3.0 -> 3.5) and the at-least-k rates
  # take Success's place; an env without subtasks keeps Success.
  per_seed = {
    0: {"chunkflow": {"success": 0.5, "avg_len": 4.0, "len>=1": 1.0, "len>=5": 0.5, "msd2": 0.1}},
    1: {"chunkflow": {"success": 0.3, "avg_len": 3.0, "len>=1": 0.9, "len>=5": 0.3, "msd2": 0.2}},
  }
  text = paper.markdown_table(paper.aggregate(per_seed), first="executor")
  header = text.splitlines()[0]
  assert header.startswith("| executor | Avg. Len | ≥1 | ≥5 | MSD-Δ²a |"), header
  assert "Success" not in header
  assert "3.500 ±" in text.splitlines()[2]
  plain = {0: {"chunkflow": {"success": 0.5, "msd2": 0.1}}}
  assert "| Success |" in paper.markdown_table(paper.aggregate(plain)).splitlines()[0]


def test_seeds_table_names_the_better_executor_not_the_configuration():
  from experiments import seeds  # pylint: disable=import-outside-toplevel

  res = {"diff_mean": -0.036, "diff_ci95": 0.022, "n": 3, "better": "second"}
  comp = {
    "configs": {"a vs b": {"AWAC, chunkflow": {"avg_len": dict(res, better="first")}}},
    "executors": {"base": {"chunkflow vs temporal_ensemble": {"avg_len": res}}},
  }
  text = seeds.markdown({}, comp, [0, 1, 2], "cmd", {"cpu"})
  assert (
    "| base | chunkflow vs temporal_ensemble | avg_len | -0.036 ± 0.022 | temporal_ensemble |"
    in text
  )
  assert "| a vs b | AWAC, chunkflow | avg_len | -0.036 ± 0.022 | a |" in text


def test_paper_variants_reuse_the_base_runs_demonstrations(tmp_path, monkeypatch):
  # The base run of each seed runs first; a variant's new run gets --demos=<its demos.hdf5>, a
  # variant folder that already holds a config resumes with the flags it had.
  import argparse

  from experiments import paper
  from experiments import seeds as seeds_lib

  started = []

  class FakeRun:
    returncode = 0

    def __init__(self, cmd, **_):
      started.append(cmd)
      folder = pathlib.Path(next(a for a in cmd if a.startswith("--out="))[len("--out=") :])
      folder.mkdir(exist_ok=True)
      (folder / "demos.hdf5").write_bytes(b"")
      (folder / "results.json").write_text("{}")

    def poll(self):
      return 0

  monkeypatch.setattr(seeds_lib.subprocess, "Popen", FakeRun)
  monkeypatch.setattr(seeds_lib.time, "sleep", lambda _: None)
  args = argparse.Namespace(jobs=2, cores_per_job=0)
  ctx = paper.Ctx(args=args, out=tmp_path, seeds=[0, 1], flags=["--x=1"])
  resumed = tmp_path / "hyper" / "O-2" / "s1"
  resumed.mkdir(parents=True)
  (resumed / "config.json").write_text("{}")
  runs = paper.train_runs(ctx, "hyper", {"default": {}, "O=2": {"overlap": 2}})
  assert runs == {
    "default": {0: ctx.base_dir(0), 1: ctx.base_dir(1)},
    "O=2": {0: tmp_path / "hyper" / "O-2" / "s0", 1: resumed},
  }
  by_folder = {pathlib.Path(c[c.index("-m") + 2][len("--out=") :]): c for c in started}
  assert [c for c in by_folder[ctx.base_dir(0)] if c.startswith("--demos")] == []
  demos = f"--demos={(ctx.base_dir(0) / 'demos.hdf5').absolute()}"
  assert by_folder[tmp_path / "hyper" / "O-2" / "s0"][-3:] == ["--x=1", "--overlap=2", demos]
  assert by_folder[resumed][-3:] == ["--x=1", "--overlap=2", "--resume"]


def test_paper_factorial_pairs_training_within_executor_and_executor_within_training(
  tmp_path, monkeypatch
):
  # Three seeds of each training with every executor's row; success of seam-aware chunkflow is
  # plain's + 0.1, 0.2, 0.3 (paired diff mean 0.2, std 0.1: the 3-seed half-width 0.248 holds 0;
  # 4 seeds would give 0.159), and
  # temporal_ensemble's equals chunkflow's in plain (a zero difference: no seeds resolve it).
  import argparse

  from experiments import paper
  from experiments.paper import trained_tables as tt

  runs = {"seam-aware": {}, "plain": {}}
  for name in runs:
    for seed in range(3):
      folder = tmp_path / name / f"s{seed}"
      folder.mkdir(parents=True)
      final = {}
      for i, ex in enumerate(tt.FACTORIAL_EXECUTORS):
        success = 0.5 + 0.01 * seed - 0.05 * i
        if ex == "temporal_ensemble" and name == "plain":
          success = 0.5 + 0.01 * seed
        if name == "seam-aware" and ex == "chunkflow":
          success += 0.1 * (seed + 1)
        final[ex] = {"success": success, "msd2": 1.0, "bjump": 0.1 * seed, "tv_l1": 1.0}
      (folder / "results.json").write_text(json.dumps({"final": final}))
      runs[name][seed] = folder
  monkeypatch.setattr(tt, "train_runs", lambda ctx, group, variants: runs)
  ctx = paper.Ctx(
    args=argparse.Namespace(quick=False, factors="", argv=["factorial"]),
    out=tmp_path,
    seeds=[0, 1, 2],
    flags=[],
  )
  tt.table_factorial(ctx)
  result = json.loads((tmp_path / "factorial.json").read_text())
  assert len(result["rows"]) == 2 * len(tt.FACTORIAL_EXECUTORS)
  training = result["effects"]["training"]["chunkflow"]["success"]
  assert training["diff_mean"] == pytest.approx(0.2)
  assert training["diff_ci95"] == pytest.approx(4.302653 * 0.1 / math.sqrt(3), rel=1e-5)
  assert training["better"] == "no clear difference" and training["seeds_to_resolve"] == 4
  same = result["effects"]["executor"]["plain: chunkflow - temporal_ensemble"]["success"]
  assert same["diff_mean"] == 0.0 and same["better"] == "no clear difference"
  text = (tmp_path / "factorial.md").read_text()
  assert "| seam-aware, chunkflow |" in text and "Training effect" in text
  # A run evaluated without one of the executors is refused, naming it.
  final = json.loads((runs["plain"][0] / "results.json").read_text())["final"]
  del final["latest"]
  (runs["plain"][0] / "results.json").write_text(json.dumps({"final": final}))
  with pytest.raises(ValueError, match="without the executors \\['latest'\\]"):
    tt.table_factorial(ctx)


def test_several_paper_tables_train_their_runs_in_one_pool_base_runs_first(tmp_path, monkeypatch):
  # `experiments.paper factorial,hyper` queues every run the two tables read, in one pool: the
  # base run of each seed, then factorial's, then hyper's variants, seed by seed; each table's
  # own train_runs call asks for exactly the groups training_groups names.
  import argparse

  from experiments import paper
  from experiments import seeds as seeds_lib

  queued = []
  monkeypatch.setattr(
    seeds_lib, "run_queue", lambda out, queue, *a, **k: queued.extend(queue) or {}
  )
  args = argparse.Namespace(factors="lambda_b", quick=False, jobs=8, cores_per_job=2)
  ctx = paper.Ctx(args=args, out=tmp_path, seeds=[0, 1], flags=["--x=1"])
  groups = [g for t in ("factorial", "hyper") for g in paper.training_groups(ctx, t)]
  paper.run_groups(ctx, groups)
  assert [(name, seed) for name, seed, _ in queued] == [
    ("base", 0),
    ("base", 1),
    ("factorial/plain", 0),
    ("factorial/plain", 1),
    ("hyper/lambda_b-0.02", 0),
    ("hyper/lambda_b-0.04", 0),
    ("hyper/lambda_b-0.02", 1),
    ("hyper/lambda_b-0.04", 1),
  ]
  assert queued[-1][2] == ["--lambda-b=0.04"]

  class Asked(Exception):
    pass

  args.factors = "lambda_b,O"
  for table in paper.TABLES:
    asked = []

    def record(ctx, group, variants, asked=asked):
      asked.append((group, variants))
      raise Asked

    for module in (paper.trained_tables, paper.figures, paper.eval_tables):
      monkeypatch.setattr(module, "train_runs", record)
    with pytest.raises(Asked):
      paper.RUNNERS[table](ctx)

    def retrained(groups):
      return [(g, v) for g, v in groups if any(v.values())]

    assert retrained(asked) == retrained(paper.training_groups(ctx, table)), table


def test_paper_factors_pick_the_rows_of_a_retraining_table(capsys):
  import argparse

  from experiments import paper

  def rows(factors, quick=False):
    ctx = paper.Ctx(argparse.Namespace(factors=factors, quick=quick), pathlib.Path(), [], [])
    return list(paper.base._variants(ctx, paper.trained_tables._hyper_variants()))

  assert rows("O,L") == ["default", "O=0", "O=2", "O=4", "L=8 (O=6)", "L=12"]
  assert rows("lambda_b") == ["default", "lambda_b=0.02", "lambda_b=0.04"]
  assert len(rows("")) == 14 and rows("", quick=True) == ["default", "lambda_tv=0.008"]
  history = paper.Ctx(argparse.Namespace(factors="p", quick=False), pathlib.Path(), [], [])
  assert len(paper.base._variants(history, paper.trained_tables._history_variants())) == 7
  assert paper.factors()[:6] == ["lambda_tv", "lambda_d2", "lambda_b", "lambda_prior", "O", "L"]
  assert paper.factors()[6:] == ["p", "awac_smoothness", "beta_kl", "lambda_h", "w_max"]
  # rl's rows are picked by the config field they set.
  rl = paper.Ctx(argparse.Namespace(factors="awac_smoothness", quick=False), pathlib.Path(), [], [])
  assert list(paper.base._variants(rl, paper.trained_tables.RL_VARIANTS)) == [
    "AWAC (ours)",
    "AWAC w/o continuity & seam",
  ]
  with pytest.raises(SystemExit):
    paper.main(["hyper", "--factors", "O,overlap"])
  assert "--factors: unknown ['overlap']" in capsys.readouterr().err


def test_paper_spectrum_averages_seeds_whose_welch_grids_differ(tmp_path, monkeypatch):
  # Welch's grid follows each run's shortest episode, so two seeds of a variant can have 24 and
  # 26 frequency bins; the table interpolates them onto the coarsest grid (it once crashed).
  import argparse

  from experiments import paper

  def curve(n):  # PSD = 2 f + 1 on n bins over 0..5 Hz
    f = np.linspace(0.0, 5.0, n)
    return {"freqs": f.tolist(), "power": (2 * f + 1).tolist(), "seam_sq": 0.1, "S": 2}

  curves = {tmp_path / "s0": curve(24), tmp_path / "s1": curve(26)}
  monkeypatch.setattr(
    paper.figures,
    "train_runs",
    lambda ctx, group, variants: {"default": {0: tmp_path / "s0", 1: tmp_path / "s1"}},
  )
  monkeypatch.setattr(paper.figures, "_spectrum_and_seams", lambda ctx, run_dir: curves[run_dir])
  args = argparse.Namespace(quick=False, factors="", argv=["spectrum"])
  paper.figures.table_spectrum(paper.Ctx(args=args, out=tmp_path, seeds=[0, 1], flags=[]))
  got = json.loads((tmp_path / "spectrum.json").read_text())["curves"]["default"]
  assert len(got["freqs"]) == 24 and np.array(got["per_seed"]).shape == (2, 24)
  np.testing.assert_allclose(got["mean"], 2 * np.linspace(0.0, 5.0, 24) + 1, rtol=1e-12)
  assert (tmp_path / "spectrum.png").is_file()


def test_paper_seam_theory_compares_the_per_position_discrepancy_with_s_squared(
  tmp_path, monkeypatch
):
  # The bound is on one overlap position's E‖δ_t‖²; the cached value sums the O positions.
  import argparse

  from experiments import paper

  geometry = {"default": (10, 8, 0.08), "O=4": (10, 4, 0.36), "O=0": (10, 0, float("nan"))}
  runs = {name: {0: tmp_path / name} for name in geometry}
  cached = {
    tmp_path / name: {"L": L, "O": O, "S": L - O, "seam_sq": sq}
    for name, (L, O, sq) in geometry.items()
  }
  monkeypatch.setattr(paper.figures, "train_runs", lambda ctx, group, variants: runs)
  monkeypatch.setattr(paper.figures, "_spectrum_and_seams", lambda ctx, run_dir: cached[run_dir])
  args = argparse.Namespace(quick=False, factors="", argv=["seam_theory"])
  paper.figures.table_seam_theory(paper.Ctx(args=args, out=tmp_path, seeds=[0], flags=[]))
  got = json.loads((tmp_path / "seam_theory.json").read_text())
  assert set(got["rows"]) == {"default", "O=4"}  # O = 0 has no overlap
  per = {k: r["seam_sq_per_position"]["mean"] for k, r in got["rows"].items()}
  assert per == pytest.approx({"default": 0.01, "O=4": 0.09})  # 0.08 / 8, 0.36 / 4
  # per position = C S² exactly (S = 2, 6 with C = 0.0025): the fit recovers C.
  assert got["C"] == pytest.approx(0.0025)


def test_bench_paper_quick_times_each_table_in_its_own_empty_folder(tmp_path, monkeypatch):
  from experiments import bench_paper_quick as bench

  with pytest.raises(SystemExit):
    bench.build_parser().parse_args(["--tables", "main,nope"])
  calls, real_run = [], subprocess.run

  def fake_run(cmd, **kwargs):
    if cmd[1:3] != ["-m", "experiments.paper"]:  # provenance's git calls
      return real_run(cmd, **kwargs)
    folder = pathlib.Path(cmd[-1].removeprefix("--out="))
    calls.append((cmd[3], folder, folder.exists()))
    return subprocess.CompletedProcess(cmd, 1 if cmd[3] == "rl" else 0, "", "boom")

  monkeypatch.setattr(bench.subprocess, "run", fake_run)
  rc = bench.main(["--tables", "main,rl", "--out", str(tmp_path)])
  assert rc == 1  # a failing table fails the benchmark
  assert [c[0] for c in calls] == ["main", "rl"]
  assert calls[0][1] != calls[1][1] and not any(c[2] for c in calls)  # fresh folders
  record = json.loads((tmp_path / "bench_paper_quick.json").read_text())
  assert [(r["table"], r["rc"]) for r in record["rows"]] == [("main", 0), ("rl", 1)]
  assert record["rows"][1]["tail"].endswith("boom") and "--quick" not in record["rows"][0]["tail"]
  assert "| rl |" in (tmp_path / "bench_paper_quick.md").read_text()


def test_share_compilation_cache_configures_this_process_and_its_children(tmp_path, monkeypatch):
  # experiments.paper once set $JAX_COMPILATION_CACHE_DIR after jax was imported: its runs
  # shared a cache, but the table's own process never used it and compiled every env step again.
  import jax  # pylint: disable=import-outside-toplevel

  before = (
    jax.config.jax_compilation_cache_dir,
    jax.config.jax_persistent_cache_min_compile_time_secs,
  )
  monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
  monkeypatch.delenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", raising=False)
  try:
    jax.config.update("jax_compilation_cache_dir", None)
    assert common.share_compilation_cache(tmp_path / "c") == str(tmp_path / "c")
    assert jax.config.jax_compilation_cache_dir == str(tmp_path / "c")
    assert jax.config.jax_persistent_cache_min_compile_time_secs == 0.0
    assert os.environ["JAX_COMPILATION_CACHE_DIR"] == str(tmp_path / "c")
    assert os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] == "0.0"
    # A cache already configured is kept (and exported to the children).
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "mine"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    assert common.share_compilation_cache(tmp_path / "c") == str(tmp_path / "mine")
    assert os.environ["JAX_COMPILATION_CACHE_DIR"] == str(tmp_path / "mine")
    assert os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] == "0.5"
  finally:
    jax.config.update("jax_compilation_cache_dir", before[0])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", before[1])


def test_paper_quick_defaults_to_one_seed():
  from experiments import paper

  def seeds(*argv):
    return paper.seeds_of(paper.build_parser().parse_args(["main", *argv]))

  assert seeds() == [0, 1, 2]
  assert seeds("--quick") == [0]
  assert seeds("--quick", "--seeds", "0,2") == [0, 2]


def test_eval_checkpoint_faults_are_one_error_line(tmp_path, capsys):
  from cfjax import run_start, train  # pylint: disable=import-outside-toplevel
  from experiments import eval_checkpoint  # pylint: disable=import-outside-toplevel

  missing = tmp_path / "nope"
  assert eval_checkpoint.main(["--run", str(missing)]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert err == [f"error: --run {missing}: no run there (no config.json of python -m cfjax.train)"]
  with pytest.raises(SystemExit):
    eval_checkpoint.main(["--run", str(missing), "--eval-envs=-1"])
  assert "--eval-envs must be >= 1" in capsys.readouterr().err
  # A run folder whose start stopped before its demos: named, one line.
  run = tmp_path / "run"
  run_start.prepare_run_dir(train.config_from_args(["--preset=smoke", f"--out={run}"]))
  assert eval_checkpoint.main(["--run", str(run), "--stage", "awac_final"]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and "has no demos.hdf5" in err[0], err


def test_eval_checkpoint_executor_specs_set_any_kind_option_by_name():
  from cfjax import chunking  # pylint: disable=import-outside-toplevel
  from experiments import eval_checkpoint  # pylint: disable=import-outside-toplevel

  run = config_lib.TrainConfig(blend_against="plan")
  base = chunking.ChunkSpec(10, 8)

  def built(text):
    return eval_checkpoint.parse_executor(text, base, run)

  name, rtc = built("rtc_b50:rtc max_guidance=50")
  assert name == "rtc_b50" and rtc.max_guidance == 50.0 and rtc.guidance_schedule == "exp"
  assert built("r:rtc")[1].max_guidance == chunking.DEFAULT_MAX_GUIDANCE  # the kind's default
  bid = built("b:bid num_samples=4 guidance_schedule=linear d=1")[1]
  assert (bid.num_samples, bid.guidance_schedule, bid.spec.d) == (4, "linear", 1)
  assert built("x:blend")[1].blend_against == "plan"  # the run's blend source
  raw = built("x:blend against=raw O=4")[1]
  assert (raw.blend_against, raw.spec.O, raw.query_period) == ("raw", 4, 6)
  assert built("e:ema alpha=0.5")[1].alpha == 0.5
  for text, says in [
    ("r:rtc max_guidance=-1", "max_guidance (RTC's guidance-weight clip β) must be > 0"),
    ("r:rtc num_samples=4", "executor 'rtc' got unknown options ['num_samples']"),
    ("r:rtc beta=4", "unknown executor options ['beta'] in 'r:rtc beta=4'; allowed: L, O, d"),
    ("r:rtc fast", "executor options are key=value, got ['fast']"),
    ("r:rtc O=six", "executor geometry L=, O= and d= must be ints, got 'r:rtc O=six'"),
    ("b:bid num_samples=4.5", "num_samples (BID's draws per decision) must be an int >= 1"),
  ]:
    with pytest.raises(ValueError, match=re.escape(says)):
      built(text)


def test_train_config_reports_the_cli_s_reason():
  with pytest.raises(ValueError, match="argument --bc-steps: invalid int value: 'abc'"):
    common.train_config(["--bc-steps=abc"])


@pytest.mark.parametrize(
  "argv,message",
  [
    (["main", "--env=nope"], "--env='nope' is not a registered env"),
    (["main", "--eval-envs=-1"], "--eval-envs must be >= 1"),
    (["main", "--flags", "bc-steps=abc"], "argument --bc-steps: invalid int value: 'abc'"),
  ],
)
def test_paper_checks_its_flags_before_any_run(tmp_path, argv, message, capsys):
  from experiments import paper  # pylint: disable=import-outside-toplevel

  out = tmp_path / "tables"
  with pytest.raises(SystemExit) as info:
    paper.main([*argv, f"--out={out}"])
  assert info.value.code == 2 and message in capsys.readouterr().err
  assert not out.exists()  # nothing was started
  afile = tmp_path / "afile"
  afile.write_text("")
  with pytest.raises(SystemExit):
    paper.main(["main", f"--out={afile}"])
  assert "is a file; give a folder" in capsys.readouterr().err


def test_experiments_run_from_any_folder(tmp_path):
  # They are installed with the package (pyproject), not only importable from the repository.
  env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
  done = subprocess.run(
    [sys.executable, "-m", "experiments.seeds", "--help"],
    cwd=tmp_path,
    env=env,
    capture_output=True,
    text=True,
    timeout=300,
    check=False,
  )
  assert done.returncode == 0 and "usage" in done.stdout, done.stderr[-2000:]


def test_fit_by_precision_bins_errors_at_the_reference_sigma_quantiles():
  # Two steps × two dims, the second step padded; reference σ 0.1, 0.2 on the valid step, so
  # two bins split them: the precise bin holds dim 0, the loose one dim 1.
  from experiments import fit_by_precision as fbp

  sigma = np.array([[[0.1, 0.2], [9.0, 9.0]]])
  mask = np.array([[True, False]])
  errors = {"a": np.array([[[1.0, 3.0], [50.0, 50.0]]]), "b": np.array([[[2.0, 2.0], [0.0, 0.0]]])}
  table = fbp.binned(errors, sigma, mask, 2)
  assert table["share"] == [0.5, 0.5]
  np.testing.assert_allclose(table["sigma"], [0.1, 0.2])
  assert table["a"] == [1.0, 3.0, 2.0] and table["b"] == [2.0, 2.0, 2.0]
  # Over two seeds (the second's errors doubled): mean 1.5, 4.5, 3 with Student-t intervals.
  twice = {k: [2 * v for v in vals] if k in ("a", "b") else vals for k, vals in table.items()}
  both = fbp.over_seeds([table, twice])
  assert [c["mean"] for c in both["a"]] == [1.5, 4.5, 3.0]
  # 1 and 2: sample std 1/sqrt(2), sem 0.5, half-width t_{.975, 1} * 0.5.
  assert both["a"][0]["ci95"] == pytest.approx(12.706205 * 0.5, rel=1e-5)
  assert "| a | 1.0000 | 3.0000 | 2.0000 |" in fbp.markdown(fbp.over_seeds([table]), ["a"], 2)


def test_replan_agreement_compares_the_overlap_by_hand():
  # L = 3, S = 1: the overlap is the old chunk's steps 1, 2 against the new chunk's 0, 1.
  from experiments import replan_agreement as ra

  old = np.array([[[0.0], [1.0], [2.0]]])
  new = np.array([[[1.5], [2.0], [9.0]]])
  y_old, y_new = np.array([[[0.0], [1.0], [2.0]]]), np.array([[[1.0], [2.0], [3.0]]])
  ones = np.ones((1, 3))
  got = ra.overlap_agreement(old, new, y_old, y_new, ones, ones, 1)
  assert got == {"disagreement": 0.25, "error_old": 0.0, "error_new": 0.25, "ratio": 1.0}
  # The new window's step 1 padded: only j = 0 counts.
  padded = ra.overlap_agreement(old, new, y_old, y_new, ones, np.array([[1.0, 0.0, 0.0]]), 1)
  assert padded["disagreement"] == 0.5 and padded["error_new"] == 0.5
  with pytest.raises(ValueError, match="no overlap to compare: L = 3, S = 3"):
    ra.overlap_agreement(old, new, y_old, y_new, ones, ones, 3)
  # Closed loop: chunks [B = 1, K = 3, L = 3, A = 1] queried every S = 1 step; query 2 not
  # valid. Pair (0, 1): |[1.5, 2] - [1, 2]| = 0.5, 0, mean 0.25; pair (1, 2) left out.
  chunks = np.array([[[[0.0], [1.0], [2.0]], [[1.5], [2.0], [9.0]], [[7.0], [7.0], [7.0]]]])
  assert ra.chunk_disagreement(chunks, np.array([[1, 1, 0]]), 1) == 0.25
  all_valid = ra.chunk_disagreement(chunks, np.array([[1, 1, 1]]), 1)
  assert all_valid == pytest.approx((0.5 + 0.0 + 5.0 + 2.0) / 4)  # + |[7, 7] - [2, 9]|
  with pytest.raises(ValueError, match="no consecutive queries to compare: O = 2, pairs 0"):
    ra.chunk_disagreement(chunks, np.array([[1, 0, 1]]), 1)
  got["closed_loop"] = float("nan")  # not asked for: n/a
  table = {"a": {m: common.summary([v]) for m, v in got.items()}}
  assert "| a | 0.2500 | 0.0000 | 0.2500 | 1.0000 | n/a |" in ra.markdown(table, ["a"])


def test_replan_agreement_s_open_loop_error_of_each_executor_by_hand():
  # One episode of T = 8 steps, 7 valid, A = 1; the chunk queried at step t predicts step t + j
  # with error j * δ. An executor's action at t then errs by δ times the age of what it
  # executes: `none` (L = 4, back to back) t mod 4, `latest` (S = 2) t mod 2; a constant offset
  # of every entry is every executor's error (their weights sum to one).
  from cfjax import chunking
  from experiments import replan_agreement as ra

  T, L, delta = 8, 4, 0.1
  y = np.arange(T + L, dtype=np.float32) ** 2 / 10  # demonstrator's actions, any values
  chunks = np.array([[y[t + j] + j * delta for j in range(L)] for t in range(T)])
  chunks = chunks[None, :, :, None].astype(np.float32)  # [N = 1, T, L, A = 1]
  actions, length = y[None, :T, None], np.array([7])
  executors = {
    "none": chunking.make_executor("none", chunking.ChunkSpec(L, 0, 0)),
    "latest": chunking.make_executor("latest", chunking.ChunkSpec(L, 2, 0)),
    "blend": chunking.make_executor("blend", chunking.ChunkSpec(L, 2, 0)),
  }
  got = ra.executed_errors(chunks, actions, length, executors)
  assert got["executed/none"] == pytest.approx(delta * (0 + 1 + 2 + 3 + 0 + 1 + 2) / 7, rel=1e-5)
  assert got["executed/latest"] == pytest.approx(delta * 3 / 7, rel=1e-5)
  ages = chunking.prediction_ages(executors["blend"], T)[:7]
  assert got["executed/blend"] == pytest.approx(delta * ages.mean(), rel=1e-5)
  offset = chunks - delta * np.arange(L, dtype=np.float32)[None, None, :, None] + 0.25
  for name, value in ra.executed_errors(offset, actions, length, executors).items():
    assert value == pytest.approx(0.25, rel=1e-5), name
  with pytest.raises(ValueError, match="no valid demonstration steps"):
    ra.executed_error(actions, actions, np.array([0]))


def test_seeds_rows_of_a_bc_only_run_are_bc_rows():
  from experiments import seeds as seeds_lib

  row = {"success": 0.5}
  full = {"bc": {"chunkflow": row}, "final": {"chunkflow": row, "none": row}, "config": {}}
  assert list(seeds_lib.rows_of(full)) == ["BC, chunkflow", "AWAC, chunkflow", "AWAC, none"]
  bc_only = {**full, "final": {"chunkflow": row}, "config": {"awac_iters": 0}}
  assert list(seeds_lib.rows_of(bc_only)) == ["BC, chunkflow"]


def test_action_roughness_parts_sum_to_the_metric():
  # One episode of 4 valid steps (a fifth padded): dim 0 ramps by 1 per step (Δ = 1, Δ² = 0),
  # dim 1 switches once from 0 to 2 (Δ² = +2, -2 around the switch).
  from experiments import action_roughness as ar

  actions = np.array([[[0.0, 0.0], [1.0, 0.0], [2.0, 2.0], [3.0, 2.0], [99.0, 99.0]]])
  valid = np.array([[True, True, True, True, False]])
  np.testing.assert_allclose(ar.per_dimension(actions, valid, 1), [1.0, 4.0 / 3.0])
  np.testing.assert_allclose(ar.per_dimension(actions, valid, 2), [0.0, 4.0])


def test_template_seeds_fill_run_templates():
  assert common.template_seeds("", ["runs/a"]) == [None]
  assert common.template_seeds("0,2", ["runs/a/s{seed}"]) == [0, 2]
  with pytest.raises(ValueError, match=r"placeholder: \['runs/b'\]"):
    common.template_seeds("0", ["runs/a/s{seed}", "runs/b"])


def test_awac_sensitivity_perturbs_each_float_entry_by_its_relative_step_and_pairs_rows(
  tmp_path, capsys
):
  import jax
  import jax.numpy as jnp

  from experiments import awac_sensitivity as sens

  params = {"w": jnp.full((3, 2), 2.0), "b": jnp.array([-4.0, 0.0]), "n": jnp.array([3])}
  key = jax.random.PRNGKey(0)
  out = jax.jit(lambda p: sens.perturbed(p, key, 1e-3))(params)
  leaves, _ = jax.tree_util.tree_flatten(params)
  for i, (name, leaf) in enumerate(zip(sorted(params), leaves)):
    if name == "n":
      assert out["n"].dtype == params["n"].dtype and int(out["n"][0]) == 3
      continue
    eps = jax.random.normal(jax.random.fold_in(key, i), leaf.shape)
    np.testing.assert_allclose(out[name], leaf * (1 + 1e-3 * eps), rtol=1e-6)
  assert float(out["b"][1]) == 0.0  # a zero entry stays zero: the step is relative
  # Per-seed successes: recorded 0.9, 0.8; rerun equal; perturbed 0.8, 0.9 -> diff 0, |diff| 0.1.
  agg = {
    row: {m: {"per_seed": dict(enumerate(v))} for m in ("success", "msd2", "bjump")}
    for row, v in {
      "recorded": (0.9, 0.8),
      "rerun": (0.9, 0.8),
      "perturbed 1e-07": (0.8, 0.9),
    }.items()
  }
  diffs = sens.effects(agg, 1e-7)
  assert diffs["rerun - recorded"]["success"]["diff_mean"] == 0.0
  moved = diffs["perturbed - rerun"]["success"]
  assert moved["diff_mean"] == pytest.approx(0.0) and moved["mean_abs"] == pytest.approx(0.1)
  # A folder without finished base runs is one error naming the seeds.
  with pytest.raises(SystemExit):
    sens.main([str(tmp_path), "--seeds", "0,3"])
  assert "no finished base run for seeds [0, 3]" in capsys.readouterr().err


def test_sharing_the_compilation_cache_sets_cfjax_s_xla_flags_before_any_computation(tmp_path):
  # An experiment that makes a key right after share_compilation_cache (awac_sensitivity did,
  # before cfjax was imported) must still compute under cfjax's CPU flags.
  code = (
    "import os, sys\n"
    "from experiments import common\n"
    f"common.share_compilation_cache({str(tmp_path)!r})\n"
    "import jax\n"
    "jax.random.PRNGKey(0)\n"
    "seen = os.environ.get('XLA_FLAGS', '')  # what XLA read when the backend started\n"
    "from cfjax import _platform\n"
    "want = _platform.configure_xla_flags({})\n"
    "print(repr(seen), repr(want))\n"
    "sys.exit(0 if all(f in seen for f in want.split()) else 1)\n"
  )
  env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
  env["PYTHONPATH"] = str(pathlib.Path(__file__).resolve().parents[1])
  done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
  assert done.returncode == 0, done.stdout + done.stderr


def test_awac_first_updates_refuses_a_folder_without_a_run_and_bad_counts(tmp_path, capsys):
  from experiments import awac_first_updates as afu

  with pytest.raises(SystemExit):
    afu.main([str(tmp_path / "none")])
  assert "no run to resume" in capsys.readouterr().err
  with pytest.raises(SystemExit):
    afu.main([str(tmp_path), "--updates", "0,10"])
  assert "--updates: expected comma-separated positive ints" in capsys.readouterr().err


def test_paper_refuses_an_unknown_table_in_a_list_naming_it(capsys):
  from experiments import paper

  with pytest.raises(SystemExit):
    paper.main(["factorial,nosuch"])
  err = capsys.readouterr().err
  assert "table: unknown ['nosuch']; choose from main, stabilizers" in err
  with pytest.raises(SystemExit):
    paper.main(["main", "--cores-per-job", "-1"])
  assert "--cores-per-job >= 0, got 1, -1" in capsys.readouterr().err


def test_paper_latency_crosses_heads_executors_and_delays_and_finds_the_kept_delay(
  tmp_path, monkeypatch
):
  # Two seeds, both heads; fake evaluations: success = 0.8 - 0.05 d for chunkflow and 0.8 -
  # 0.3 d elsewhere, so chunkflow keeps 90% of 0.8 (0.72) up to d = 1 and the others at d = 0
  # only. With L = 8, O = 3 (S = 5) the delays run 0..3 (d <= min(S, O)).
  import argparse
  import types

  from experiments import paper
  from experiments.paper import eval_tables as et

  assert et.largest_kept_delay({0: 1.0, 1: 0.95, 2: 0.9, 3: 0.5, 4: 0.95}) == 2
  assert et.largest_kept_delay({0: 0.0, 1: 0.0}) == 1  # nothing to lose
  assert et.latency_executors("gaussian") == (
    "chunkflow",
    "temporal_ensemble",
    "latest",
    "bid",
    "bid_contrast",
  )
  assert et.latency_executors("flow")[-1] == "rtc"
  assert et.latency_executors("flow_rtc_train") == ("chunkflow", "rtc_train")
  runs = {h: {s: tmp_path / h / f"s{s}" for s in (0, 1)} for h in et.LATENCY_HEADS}
  monkeypatch.setattr(et, "train_runs", lambda ctx, group, variants: runs)
  monkeypatch.setattr(
    et.common, "run_config", lambda d: types.SimpleNamespace(chunk_len=8, overlap=3)
  )
  asked = []

  def fake_eval(ctx, seed, make_executors, jitter=None, run_dir=None):
    config = types.SimpleNamespace(chunk_len=8, overlap=3, **_executor_fields())
    built = make_executors(config)
    d = next(iter(built.values())).spec.d
    asked.append((run_dir.parent.name, seed, d, tuple(built)))
    slope = {"chunkflow": 0.05}
    offset = 0.1 * seed  # seeds differ; pairing removes it
    return {n: {"success": 0.8 - slope.get(n, 0.3) * d + offset, "arl": 1.0} for n in built}

  monkeypatch.setattr(et, "evaluate_executors", fake_eval)
  ctx = paper.Ctx(
    args=argparse.Namespace(quick=False, factors="", argv=["latency"]),
    out=tmp_path,
    seeds=[0, 1],
    flags=[],
  )
  et.table_latency(ctx)
  assert sorted({(h, d) for h, _, d, _ in asked}) == [
    (h, d) for h in ("flow", "flow_rtc_train", "gaussian") for d in range(4)
  ]
  assert {names for h, _, _, names in asked if h == "flow_rtc_train"} == {
    ("chunkflow", "rtc_train")
  }
  result = json.loads((tmp_path / "latency.json").read_text())
  assert result["rows"]["flow · rtc · d=3"]["success"]["mean"] == pytest.approx(0.8 - 0.9 + 0.05)
  # Paired over seeds: the seed offset cancels, so each difference is exact, interval 0.
  d0 = result["against_d0"]["flow · bid · d=2"]["success"]
  assert d0["diff_mean"] == pytest.approx(-0.6) and d0["diff_ci95"] == pytest.approx(0, abs=1e-9)
  assert d0["better"] == "second"  # d = 0 is better
  vs = result["against_chunkflow"]["gaussian · latest − chunkflow · d=1"]["success"]
  assert vs["diff_mean"] == pytest.approx(-0.25) and vs["n"] == 2
  assert "gaussian · chunkflow − chunkflow · d=1" not in result["against_chunkflow"]
  assert "flow · rtc · d=0" not in result["against_d0"]
  # The RTC-trained policy's own executor against the blend of that same policy.
  vs = result["against_chunkflow"]["flow_rtc_train · rtc_train − chunkflow · d=2"]["success"]
  assert vs["diff_mean"] == pytest.approx(-0.5)
  assert "gaussian · rtc · d=0" not in result["rows"]
  # chunkflow: 0.8, 0.75, 0.7 (< 0.72 at d = 2): kept to d = 1; the others to d = 0.
  assert result["kept_delay"]["gaussian · chunkflow"]["kept_delay"]["mean"] == 1.0
  assert result["kept_delay"]["flow · bid"]["kept_delay"]["mean"] == 0.0
  assert "Largest d at which each executor keeps" in (tmp_path / "latency.md").read_text()
  assert paper.training_groups(ctx, "latency") == [("latency", et.LATENCY_HEADS)]


def _executor_fields():
  """The TrainConfig fields the registered executors' options read, at their defaults."""
  import dataclasses

  from cfjax import config as config_lib

  return {
    f.name: f.default
    for f in dataclasses.fields(config_lib.TrainConfig)
    if f.name not in ("chunk_len", "overlap")
  }
