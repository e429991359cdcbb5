"""End to end: `python -m cfjax.train` smoke run, resume after a kill, refusals, CLI errors.

The smoke run uses ``arm_reach`` (the cheapest env with an expert; its distance measure moves in
a run this short) with the ``smoke`` preset and two executors, so the whole file stays within
a few minutes on a 2-core CPU.
"""

import io
import json
import os
import pathlib
import stat
import subprocess
import sys

import cfjax  # noqa: F401
import jax
import numpy as np
import pytest

import envs
import imageio.v3 as iio
from cfjax import bc as bc_lib
from cfjax import checkpoint as ckpt
from cfjax import config as config_lib
from cfjax import executors as executors_lib
from cfjax import plan as plan_lib
from cfjax import (
  data,
  errors,
  evaluation,
  fileio,
  finished_runs,
  networks,
  pipeline,
  run_folder,
  run_start,
)
from cfjax import train, video

SMOKE = ["--env=arm_reach", "--preset=smoke", "--eval-executors=chunkflow,none"]
ROOT = pathlib.Path(__file__).resolve().parents[1]


def _config(out, *extra):
  return train.config_from_args([*SMOKE, f"--out={out}", *extra])


def _cli_env(**extra) -> dict:
  """The environment of a CLI subprocess: the repository importable (the suite's JAX
  compilation cache comes with os.environ: tests/conftest.py)."""
  return dict(
    os.environ,
    PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])),
    **extra,
  )


def _smoke_argv(smoke_run, out) -> list[str]:
  """The smoke run's command into ``out``, on its demonstrations."""
  demos = pathlib.Path(smoke_run["run_dir"]) / "demos.hdf5"
  return [sys.executable, "-m", "cfjax.train", *SMOKE, f"--out={out}", f"--demos={demos}"]


def _assert_the_smoke_run_s_metrics(smoke_run, out, context) -> None:
  """Every BC and final metric of the run in ``out`` equals the smoke run's (but ARL)."""
  results = json.loads((out / "results.json").read_text())
  for stage, key in (("bc_results", "bc"), ("results", "final")):
    for name, row in smoke_run[stage].items():
      for metric, value in row.items():
        if metric != "arl":
          assert results[key][name][metric] == pytest.approx(
            value, rel=1e-6, abs=1e-9, nan_ok=True
          ), (context, stage, metric)


def _cli(cwd, *argv, timeout=900):
  """``python -m cfjax.train ARGV`` in a fresh process with working directory ``cwd``, as a
  user runs it (the suite's JAX compilation cache shared through the environment)."""
  return subprocess.run(
    [sys.executable, "-m", "cfjax.train", *argv],
    cwd=cwd,
    env=_cli_env(),
    capture_output=True,
    text=True,
    timeout=timeout,
    check=False,
  )


@pytest.fixture(scope="module")
def smoke_cwd(tmp_path_factory):
  """The smoke run made by the real CLI from an unrelated working directory with the default
  run folder (no --out): ``runs/arm_reach-smoke-s0`` relative to it."""
  cwd = tmp_path_factory.mktemp("user_cwd")
  done = _cli(cwd, *SMOKE)
  assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
  return cwd, done


@pytest.fixture(scope="module")
def smoke_run(smoke_cwd):
  """The smoke run's results, read back from its folder as ``train.train`` returns them."""
  run_dir = smoke_cwd[0] / "runs" / "arm_reach-smoke-s0"
  stored = fileio.read_json(run_dir / "config.json")
  stored.pop("out_given")
  results = fileio.read_json(run_dir / "results.json")
  return {
    "run_dir": str(run_dir),
    "report": str(run_dir / "report.md"),
    "config": config_lib.TrainConfig(**stored),
    "results": results["final"],
    "bc_results": results["bc"],
  }


def test_default_relative_run_folder_from_the_cli(smoke_cwd):
  # The README's command with no --out, from a working directory unrelated to the repository:
  # the run folder is created there, stored absolute, with what was given beside it.
  cwd, done = smoke_cwd
  run_dir = cwd / "runs" / "arm_reach-smoke-s0"
  assert f"report: {run_dir / 'report.md'}" in done.stdout
  stored = json.loads((run_dir / "config.json").read_text())
  assert stored["out"] == str(run_dir) and stored["out_given"] == ""
  # --resume there (still no --out) of the finished run does nothing: the report and results
  # stay as they were (the wall time included), and nothing is recomputed.
  results = (run_dir / "results.json").read_bytes()
  again = _cli(cwd, *SMOKE, "--resume")
  assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
  assert "finished earlier (nothing to resume)" in again.stdout, again.stdout[-3000:]
  assert f"report: {run_dir / 'report.md'}" in again.stdout
  assert (run_dir / "results.json").read_bytes() == results
  # With a changed flag that may change on resume (here the log interval) it re-evaluates:
  # both training stages are skipped, and the provenance gains a second entry.
  again = _cli(cwd, *SMOKE, "--resume", "--log-every=25")
  assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
  assert "bc: finished earlier" in again.stdout and "awac: finished earlier" in again.stdout
  origin = json.loads((run_dir / "provenance.json").read_text())
  assert [entry["resumed"] for entry in origin] == [False, True]
  assert set(origin[0]["versions"]) >= {
    "jax",
    "jaxlib",
    "mujoco",
    "mujoco-mjx",
    "brax",
    "flax",
    "optax",
    "orbax-checkpoint",
    "chex",
    "numpy",
  }
  report = (run_dir / "report.md").read_text()
  assert "git commit" in report and "jax " + origin[0]["versions"]["jax"] in report


def test_relative_out_is_resolved_once(tmp_path, monkeypatch):
  # A relative --out is made absolute against the working directory at the start; a later
  # chdir does not move the run (Orbax refuses relative checkpoint paths).
  monkeypatch.chdir(tmp_path)
  run_dir, config = run_start.prepare_run_dir(_config("rel/run"))
  assert run_dir == tmp_path / "rel" / "run" and config.out == str(run_dir)
  stored = json.loads((run_dir / "config.json").read_text())
  assert stored["out_given"] == "rel/run" and stored["out"] == str(run_dir)
  with ckpt.open_run_checkpoints("rel/run") as manager:
    assert manager.directory.is_absolute()


def test_same_seed_gives_identical_metrics(smoke_run, tmp_path):
  # Same seed, machine and versions: a second smoke run, in this process and another folder,
  # reproduces every metric of the CLI's run exactly (ARL is a wall-clock time).
  again = train.train(_config(tmp_path / "again"))
  for stage in ("bc_results", "results"):
    for name, row in smoke_run[stage].items():
      assert set(again[stage][name]) == set(row)
      for key, value in row.items():
        if key == "arl":
          continue
        assert again[stage][name][key] == pytest.approx(value, rel=0, abs=0, nan_ok=True), (
          stage,
          name,
          key,
        )


def test_smoke_run_beats_untrained_policy(smoke_run):
  config = smoke_run["config"]
  env = envs.make(config.env)
  demos = data.load_demos(pathlib.Path(smoke_run["run_dir"]) / "demos.hdf5")
  policy, _ = pipeline.build_networks(config, env, demos)
  untrained = policy.init(jax.random.PRNGKey(123))
  executors = executors_lib.build(config, ["chunkflow"])
  baseline = evaluation.evaluate(
    env,
    policy,
    untrained,
    executors=executors,
    num_envs=config.eval_envs,
    seed=plan_lib.eval_seed(config.seed),
  ).table["chunkflow"]
  trained = smoke_run["results"]["chunkflow"]
  # Final fingertip-to-target distance on the same held-out resets: the trained policy ends
  # closer (an untrained one wanders around the start pose).
  assert trained["final/tcp_to_target"] < 0.8 * baseline["final/tcp_to_target"], (trained, baseline)
  for row in smoke_run["results"].values():
    assert all(
      np.isfinite(v) for k, v in row.items() if k not in ("bjump", "bratio", "bratio_step")
    )
    assert np.isfinite(row["seam_step"])  # defined for O = 0 too, unlike Bjump


def test_smoke_run_folder(smoke_run):
  run_dir = pathlib.Path(smoke_run["run_dir"])
  folder = run_folder.RunFolder(run_dir)
  files = (folder.config, folder.provenance, folder.demos, folder.metrics, folder.results)
  for path in (*files, folder.report, folder.psd, folder.trace, folder.lock):
    assert path.is_file(), path
  assert any(folder.tensorboard.iterdir()) and any(folder.checkpoints.iterdir())
  assert folder.has_run and folder.is_finished
  # Everything the run wrote is in the documented layout (videos/ and caches on request).
  documented = {name for entry, _ in run_folder.LAYOUT for name in entry.split(", ")}
  for path in run_dir.iterdir():
    assert path.name + ("/" if path.is_dir() else "") in documented, path.name
  # One permission policy for every file the run writes: what open() gives (0666 less umask).
  umask = os.umask(0)
  os.umask(umask)
  for path in (*files, folder.report, folder.psd, folder.trace):
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask, path
  report = (run_dir / "report.md").read_text()
  for header in (
    "Success",
    "MSD-Δa",
    "MSD-Δ²a",
    "MSD-Δ³a",
    "Bjump",
    "Bratio",
    "HF_ratio",
    "TV-L1",
    "Seam step",
    "ARL (ms)",
    "chunkflow",
    "none (O=0)",
    "BC only",
  ):
    assert header in report, header
  # Each stage's wall time (compile included) in results.json, report.md and one
  # metrics.jsonl record: where the time goes, for the benchmarks' profiles.
  seconds = fileio.read_json(run_dir / "results.json")["stage_seconds"]
  assert set(seconds) == {"demos", "bc", "eval_bc", "awac", "eval"}
  assert all(v > 0 for v in seconds.values())
  assert "compile included" in report
  records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
  assert [r["stage"] for r in records].count("timing") == 1
  with ckpt.open_run_checkpoints(run_dir, create=False) as manager:
    assert ckpt.latest(manager, "bc_final")[0] == 1000
    assert ckpt.latest(manager, "awac_final")[0] == 1
  records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
  assert [r["step"] for r in records if r["stage"] == "bc"] == list(range(50, 1001, 50))
  stored = json.loads((run_dir / "config.json").read_text())
  assert stored["bc_steps"] == 1000 and stored["env"] == "arm_reach"
  # The physics a run stepped is stored resolved ("auto" is C MuJoCo on this CPU), so that a
  # resume on another machine steps the same; changing it on --resume is refused.
  assert stored["env_options"] == "physics=mujoco"
  with pytest.raises(errors.RunConfigError, match=r"--env-options=physics=mjx \(the run has"):
    run_start.prepare_run_dir(
      _config(run_dir, "--resume", "--env-options=physics=mjx"), given={"env_options"}
    )
  _, same = run_start.prepare_run_dir(
    _config(run_dir, "--resume", "--env-options=physics=auto"), given={"env_options"}
  )
  assert same.env_options == "physics=mujoco"


def test_network_config_normalisers_come_from_the_demos(smoke_run):
  config = smoke_run["config"]
  env = envs.make(config.env)
  demos = data.load_demos(pathlib.Path(smoke_run["run_dir"]) / "demos.hdf5")
  valid = np.arange(demos.max_steps)[None] < demos.length[:, None]
  obs, actions = demos.obs[valid].astype(np.float64), demos.actions[valid].astype(np.float64)
  plain = config_lib.network_config(config, demos, env)
  np.testing.assert_allclose(plain.obs_shift, obs.mean(0), rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(plain.action_shift, actions.mean(0), rtol=1e-5, atol=1e-6)
  # --residual-actions: joint targets relative to obs[0:6]; the gripper stays absolute.
  resid_config = config_lib.TrainConfig(**{**config.to_dict(), "residual_actions": True})
  resid = config_lib.network_config(resid_config, demos, env)
  assert resid.residual_obs_index == (0, 1, 2, 3, 4, 5, -1)
  relative = actions.copy()
  relative[:, :6] -= obs[:, :6]
  np.testing.assert_allclose(resid.action_shift, relative.mean(0), rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(resid.action_scale, np.maximum(relative.std(0), 1e-2), rtol=1e-5)
  no_norm = config_lib.TrainConfig(**{**config.to_dict(), "normalize": False})
  assert config_lib.network_config(no_norm, demos, env).obs_shift == ()


def test_restore_finished_reopens_the_run(smoke_run):
  run_dir = smoke_run["run_dir"]
  for stage in ("bc_final", "awac_final"):
    config, env, demos, policy, _, params = finished_runs.restore_finished(run_dir, stage)
    assert config.to_dict() == {**smoke_run["config"].to_dict(), "resume": True}
    assert env.name == config.env and demos.num_episodes > 0
    fresh = policy.init(jax.random.PRNGKey(0))
    assert jax.tree_util.tree_structure(params) == jax.tree_util.tree_structure(fresh)
    assert not all(
      np.allclose(a, b)
      for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(fresh))
    )
  with pytest.raises(ValueError, match="stage"):
    finished_runs.restore_finished(run_dir, "bc")
  # The networks are the checkpoint's own (its meta's network config).
  with ckpt.open_run_checkpoints(run_dir, create=False) as manager:
    stored = ckpt.latest(manager, "awac_final")[1]["network"]
  assert policy.config == networks.NetworkConfig.from_dict(stored)


def test_loss_balance_splits_the_bc_gradient_into_its_terms(smoke_run):
  """experiments.loss_balance: a term's gradient is linear in its weight and 0 at weight 0, the
  others do not move, and the prior's is λ_prior·sign(θ) on the kernels, so its norm is
  λ_prior·sqrt(number of kernel entries)."""
  import dataclasses

  from cfjax import losses
  from experiments import loss_balance

  config, _, demos, policy, _, params = finished_runs.restore_finished(
    smoke_run["run_dir"], "bc_final"
  )
  base = config_lib.bc_config(config)
  loss = base.loss
  changed = dataclasses.replace(
    base, loss=dataclasses.replace(loss, lambda_tv=2 * loss.lambda_tv, lambda_b=0.0)
  )
  key_batch, key_hist = jax.random.split(jax.random.PRNGKey(3))
  with jax.enable_x64(True):
    params64 = loss_balance.as_float64(params)
    demos64 = loss_balance.as_float64(demos.as_jax())
    batch = data.sample_chunk_pairs(key_batch, demos64, config.spec, policy.config.p, 16)
    grads = [
      loss_balance.term_gradients(policy, config.spec, c, params64, batch, key_hist, 0)
      for c in (base, changed)
    ]
  one, two = grads
  assert min(one[t] for t in ("bc", *loss_balance.TERMS)) > 0
  assert two["tv"] == pytest.approx(2 * one["tv"], rel=1e-9)
  assert two["seam"] == 0.0
  for term in ("bc", "d2", "prior"):
    assert two[term] == pytest.approx(one[term], rel=1e-9), term
  num_kernel = float(losses.l1_prior(params, base.lambda_prior)[1]["prior/num_params"])
  assert one["prior"] == pytest.approx(base.lambda_prior * np.sqrt(num_kernel), rel=1e-6)


def test_run_on_4_devices_equals_1_device(smoke_run, tmp_path):
  # --devices=4 splits the env batches and the BC / AWAC batches over the 4 host devices
  # tests/conftest.py forces; the same seeds then give the 1-device numbers (float rounding).
  # The paper's history and blend (p = 4 against the raw chunk; the CLI defaults are p = 0
  # and the plan), so that history corruption and scheduled sampling run end to end too.
  if jax.device_count() < 4:
    pytest.skip("needs 4 devices (tests/conftest.py forces 4 host devices)")
  demos = pathlib.Path(smoke_run["run_dir"]) / "demos.hdf5"
  extra = [
    f"--demos={demos}",
    "--bc-steps=50",
    "--log-every=25",
    "--ckpt-every=50",
    "--awac-iters=1",
    "--awac-updates=5",
    "--eval-executors=chunkflow",
    "--history-len=4",
    "--blend-against=raw",
  ]
  one = train.train(_config(tmp_path / "one", *extra, "--devices=1"))
  four = train.train(_config(tmp_path / "four", *extra, "--devices=4"))
  for stage in ("bc_results", "results"):
    a, b = one[stage]["chunkflow"], four[stage]["chunkflow"]
    for key in ("success", "final/tcp_to_target", "msd2", "bjump", "hf_ratio"):
      np.testing.assert_allclose(b[key], a[key], rtol=1e-3, atol=1e-5, err_msg=f"{stage} {key}")
  with pytest.raises(SystemExit):  # 16 eval envs do not split over 3 devices
    _config(tmp_path / "bad", "--devices=3")


def test_only_process_0_writes_the_run_folder(tmp_path, monkeypatch):
  # In a multi-process run (--distributed) the other processes neither check nor write the
  # folder, and their logger prints without files.
  monkeypatch.setattr(run_start.jax, "process_index", lambda: 1)
  run_dir, config = run_start.prepare_run_dir(_config(tmp_path / "run"))
  assert config.out == str(run_dir) and not run_dir.exists()
  console = io.StringIO()
  with pipeline.RunLogger(run_dir, write_files=run_start.is_main_process(), stream=console) as log:
    log.scalars("bc", 1, {"bc/loss": 0.5})
  assert not run_dir.exists()
  assert "bc/loss=0.5000" in console.getvalue()
  monkeypatch.setattr(run_start.jax, "process_index", lambda: 0)
  run_dir, _ = run_start.prepare_run_dir(_config(tmp_path / "run"))
  assert (run_dir / "config.json").is_file()


class _Killed(Exception):
  pass


def test_killed_run_resumes_from_its_last_checkpoint(smoke_run, tmp_path, monkeypatch):
  out = tmp_path / "run"
  # Reuse the smoke run's demonstrations (the expert is tested elsewhere).
  extra = [
    f"--demos={pathlib.Path(smoke_run['run_dir']) / 'demos.hdf5'}",
    "--awac-iters=0",
    "--eval-executors=chunkflow",
    "--bc-steps=300",
  ]
  real_save = ckpt.save

  def save_then_die(manager, step, *, stage, **kw):
    path = real_save(manager, step, stage=stage, **kw)
    if stage == "bc" and step == 150:
      raise _Killed(f"killed after saving {stage} {step}")
    return path

  monkeypatch.setattr(pipeline.ckpt, "save", save_then_die)
  with pytest.raises(_Killed):
    train.train(_config(out, *extra))
  monkeypatch.setattr(pipeline.ckpt, "save", real_save)
  # Restarting without --resume refuses to overwrite the run.
  with pytest.raises(errors.RunFolderError, match="--resume"):
    train.train(_config(out, *extra))
  evaluated = []
  real_evaluate = pipeline.evaluation.evaluate

  def counting_evaluate(*args, **kw):
    evaluated.append(list(kw["executors"]))
    return real_evaluate(*args, **kw)

  monkeypatch.setattr(pipeline.evaluation, "evaluate", counting_evaluate)
  result = train.train(_config(out, *extra, "--resume"))
  # --awac-iters=0: the BC policy is the final one, evaluated once; its chunkflow row is the
  # BC evaluation (tests/test_evaluation.py: a row does not depend on the others).
  assert evaluated == [["chunkflow"]] and "eval_bc" not in result["stage_seconds"]
  assert result["bc_results"] == result["results"]
  records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
  assert [r["stage"] for r in records if r["stage"].startswith("eval")] == ["eval", "eval_bc"]
  bc_steps = [r["step"] for r in records if r["stage"] == "bc"]
  assert bc_steps == [50, 100, 150, 200, 250, 300], bc_steps  # continued, not restarted
  with ckpt.open_run_checkpoints(out, create=False) as manager:
    assert ckpt.latest(manager, "bc_final")[0] == 300
  assert np.isfinite(result["results"]["chunkflow"]["success"])

  # A checkpoint written for another chunk geometry is refused with a message naming it.
  config_path = out / "config.json"
  stored = json.loads(config_path.read_text())
  stored["overlap"] = 6
  config_path.write_text(json.dumps(stored))
  with pytest.raises(ckpt.CheckpointMismatchError, match="chunk.O"):
    train.train(_config(out, "--resume"))


def test_non_finite_loss_stops_and_keeps_last_checkpoint(smoke_run, tmp_path, monkeypatch):
  out = tmp_path / "run"
  real_make = bc_lib.make_bc_update

  def poisoned_make(*args, **kwargs):
    update = real_make(*args, **kwargs)

    def poisoned(state, demos, key):
      state, metrics = update(state, demos, key)
      if int(state.step) >= 100:
        metrics = dict(metrics, **{"bc/loss": float("nan")})
      return state, metrics

    return poisoned

  monkeypatch.setattr(pipeline.bc_lib, "make_bc_update", poisoned_make)
  demos = pathlib.Path(smoke_run["run_dir"]) / "demos.hdf5"
  with pytest.raises(errors.NonFiniteLossError, match=r"stage bc at step 100.*bc step 50"):
    train.train(_config(out, f"--demos={demos}", "--ckpt-every=50"))
  with ckpt.open_run_checkpoints(out, create=False) as manager:
    assert ckpt.latest(manager)[0] == 50


@pytest.mark.parametrize(
  "argv, message",
  [
    (["--overlap=10"], "O must satisfy 0 <= O < L=10"),
    (["--delay=3"], "d must satisfy"),
    (["--preset=huge"], "invalid choice: 'huge'"),
    (["--bc-steps=0"], "--bc-steps must be an int >= 1"),
    (["--hidden=64,x"], "--hidden must be comma-separated"),
    (["--eval-executors=chunkflow,magic"], "--eval-executors must list"),
    (["--lambda-b=-1"], "--lambda-b must be a finite number >= 0, got -1.0"),
    (["--ema-alpha=nan"], "--ema-alpha must be a finite number in (0, 1], got nan"),
    (["--te-m=nan"], "--te-m must be a finite number >= 0, got nan"),
    (["--bc-lr=inf"], "--bc-lr must be a finite number > 0, got inf"),
    (["--w-max=inf"], "--w-max must be a finite number >= 1, got inf"),
    (["--demo-action-noise=inf"], "--demo-action-noise must be a finite number >= 0"),
    (["--no-such-flag"], "unrecognized arguments"),
    (["--rollout-loop=while"], "--rollout-loop must be one of"),
    (["--log-std-min=1.0"], "log_std_min must be < log_std_max"),
    (["--normalize=maybe"], "expected a boolean"),
  ],
)
def test_cli_rejects_bad_flags(argv, message, capsys):
  with pytest.raises(SystemExit) as exit_info:
    train.main(argv)
  assert exit_info.value.code == 2
  assert message in capsys.readouterr().err


def test_cli_resume_without_run_is_an_error(tmp_path, capsys):
  assert train.main(["--env=arm_reach", f"--out={tmp_path / 'nothing'}", "--resume"]) == 2
  assert "no run to resume" in capsys.readouterr().err


def test_help_documents_every_flag(capsys):
  with pytest.raises(SystemExit):
    train.main(["--help"])
  text = capsys.readouterr().out
  for flag in (
    "--env",
    "--seed",
    "--num-envs",
    "--chunk-len",
    "--overlap",
    "--delay",
    "--lambda-tv",
    "--lambda-d2",
    "--lambda-b",
    "--lambda-prior",
    "--history-len",
    "--bc-steps",
    "--awac-iters",
    "--preset",
    "--resume",
    "--out",
  ):
    assert flag in text, flag
  assert "default:" in text


def test_sigkilled_run_resumes_to_the_same_metrics(smoke_run, tmp_path):
  # The real CLI killed with SIGKILL at random moments (seeded), once while BC runs and once
  # during AWAC or the evaluations, then resumed each time with --resume: it finishes with
  # the uninterrupted run's metrics. (The smoke preset's single AWAC iteration is checkpointed
  # only when it ends, so a kill inside it re-runs it from the BC policy with the same keys;
  # with several iterations the online replay of the finished ones is lost on resume and the
  # rest of the stage differs: docs/design.md §8.)
  import random  # pylint: disable=import-outside-toplevel
  import threading  # pylint: disable=import-outside-toplevel

  out = tmp_path / "killed"
  env = _cli_env(PYTHONUNBUFFERED="1")
  argv = _smoke_argv(smoke_run, out)
  rng = random.Random(11)
  kills = []
  for marker in ("bc step", "awac"):  # kill a random moment after this text appears
    cmd = argv + (["--resume"] if (out / "config.json").is_file() else [])
    proc = subprocess.Popen(
      cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    for line in proc.stdout:
      if marker in line:
        break
    # Keep draining its output so that it never blocks on a full pipe before the kill.
    threading.Thread(target=proc.stdout.read, daemon=True).start()
    delay = rng.uniform(0.0, 4.0)
    try:
      proc.wait(timeout=delay)
    except subprocess.TimeoutExpired:
      proc.kill()  # SIGKILL
    proc.wait()
    kills.append((marker, delay, proc.returncode))
  done = subprocess.run(
    argv + ["--resume"],
    cwd=tmp_path,
    env=env,
    capture_output=True,
    text=True,
    timeout=900,
    check=False,
  )
  assert done.returncode == 0, (kills, done.stdout[-2000:], done.stderr[-2000:])
  _assert_the_smoke_run_s_metrics(smoke_run, out, kills)
  records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
  bc_steps = [r["step"] for r in records if r["stage"] == "bc"]
  assert bc_steps == sorted(set(bc_steps)), (kills, bc_steps)  # no (stage, step) twice


def test_rollout_loop_follows_the_backend():
  # auto: the host loop on CPU (one compiled env step for everything), the compiled flat scan
  # on an accelerator (no host round trip per step); a named loop wins either way.
  auto = config_lib.TrainConfig()
  assert auto.rollout_loop == "auto"
  assert config_lib.rollout_loop(auto, backend="cpu") == "host"
  assert config_lib.rollout_loop(auto, backend="gpu") == "flat"
  assert config_lib.rollout_loop(auto, backend="tpu") == "flat"
  for loop in ("host", "flat"):
    named = config_lib.TrainConfig(rollout_loop=loop)
    assert config_lib.rollout_loop(named, backend="gpu") == loop
    assert config_lib.rollout_loop(named, backend="cpu") == loop


def _has_gl() -> bool:
  try:
    video.gl_backend()
  except video.VideoBackendError:
    return False
  return True


def test_video_renders_evaluation_episodes_with_seams_and_instruction(smoke_run, tmp_path):
  if not _has_gl():
    pytest.skip("no OpenGL backend (EGL or OSMesa) for mujoco.Renderer on this machine")
  from experiments import eval_checkpoint  # pylint: disable=import-outside-toplevel

  out = tmp_path / "ev"
  argv = ["--run", smoke_run["run_dir"], "--stage", "awac_final", "--executors"]
  argv += ["chunkflow:blend", "--eval-envs=2", "--video=1", "--video-format=gif", f"--out={out}"]
  assert eval_checkpoint.main(argv) == 0
  path = tmp_path / "ev-videos" / "episode-chunkflow-0.gif"
  frames = iio.imread(path, index=None)[..., :3]
  # One frame per valid control step of the first episode (arm_reach: 50-step horizon).
  assert 1 <= frames.shape[0] <= 50 and frames.shape[1:] == (360, 480, 3)
  # The seam marker (a red box at the bottom left) is on the steps where a new chunk takes
  # over (S = L - O = 2: t = 2, 4, ...), not on the others; the text band is on every frame.
  corner = frames[:, -10, 20].astype(int)
  red = (corner[:, 0] > 180) & (corner[:, 1] < 90)
  steps = np.arange(frames.shape[0])
  np.testing.assert_array_equal(red, (steps % 2 == 0) & (steps > 0))
  assert np.all(frames[:, 5, 200] < 40)  # the black band holding the instruction


def test_video_without_a_gl_backend_stops_at_start(tmp_path, monkeypatch, capsys):
  monkeypatch.delenv("MUJOCO_GL", raising=False)
  monkeypatch.setattr(video, "_probe", lambda backend: f"{backend} is missing")
  out = tmp_path / "never"
  assert train.main([*SMOKE, f"--out={out}", "--video=1"]) == 2
  err = capsys.readouterr().err
  assert "OpenGL backend" in err and "MUJOCO_GL=egl: egl is missing" in err
  assert "libegl" in err and "libosmesa6" in err
  assert not out.exists()  # nothing was written


def test_a_resumed_video_run_checks_its_stored_video_at_start(tmp_path, monkeypatch, capsys):
  # --video=1 is stored; a plain --resume on a node without GL stops before any work.
  monkeypatch.delenv("MUJOCO_GL", raising=False)
  out = tmp_path / "run"
  run_start.prepare_run_dir(train.config_from_args([*SMOKE, f"--out={out}", "--video=1"]))
  monkeypatch.setattr(video, "_probe", lambda backend: f"{backend} is missing")
  monkeypatch.setattr(pipeline, "_run_locked", lambda *a: pytest.fail("the run went on"))
  assert train.main([*SMOKE, f"--out={out}", "--resume"]) == 2
  assert "OpenGL backend" in capsys.readouterr().err
  assert not (out / "demos.hdf5").exists()


def test_a_bad_mujoco_gl_is_one_line_and_only_where_rendering_is_asked_for(tmp_path):
  env = dict(os.environ, MUJOCO_GL="bogus")
  plain = subprocess.run(
    [sys.executable, "-c", "import envs; envs.make('arm_reach'); print('ok')"],
    cwd=ROOT,
    env=env,
    capture_output=True,
    text=True,
    timeout=300,
    check=False,
  )
  assert plain.returncode == 0 and plain.stdout.strip().endswith("ok"), plain.stderr[-2000:]
  done = subprocess.run(
    [sys.executable, "-m", "cfjax.train", *SMOKE, f"--out={tmp_path / 'v'}", "--video=1"],
    cwd=ROOT,
    env=env,
    capture_output=True,
    text=True,
    timeout=300,
    check=False,
  )
  assert done.returncode == 2, done.stderr[-2000:]
  assert done.stderr.strip().splitlines() == [
    "error: --video: MUJOCO_GL='bogus' names no OpenGL backend; set it to egl, osmesa or glx "
    "(or unset it to let cfjax pick one)"
  ]
  assert not (tmp_path / "v").exists()


def test_replan_agreement_runs_on_a_finished_run_with_its_defaults(smoke_run, tmp_path):
  # The diagnostic on a run folder as a user runs it (its default open-loop executors
  # included; fewer window pairs for time): every metric comes back finite, the executors'
  # errors positive, and the Markdown has both tables.
  from experiments import replan_agreement as ra  # pylint: disable=import-outside-toplevel

  out = tmp_path / "ra"
  assert ra.main([smoke_run["run_dir"], "--windows", "64", f"--out={out}"]) == 0
  (row,) = fileio.read_json(out.with_suffix(".json"))["per_seed"][smoke_run["run_dir"]].values()
  assert set(row) == {*ra.METRICS, *ra.EXECUTED_METRICS}
  assert all(np.isfinite(row[m]) for m in ra.METRICS if m != "closed_loop")
  assert all(row[m] > 0 for m in ra.EXECUTED_METRICS), row
  text = out.with_suffix(".md").read_text()
  assert "| run | disagreement |" in text
  assert "| run | executed/chunkflow | executed/temporal_ensemble |" in text


def test_eval_checkpoint_reproduces_the_run_s_own_rows(smoke_run, tmp_path, capsys):
  # A registered name is built from the run's config, and a bare 'blend' blends against the
  # run's own source (--blend-against=plan by default), so both give the run's chunkflow row.
  from experiments import eval_checkpoint  # pylint: disable=import-outside-toplevel

  out = tmp_path / "ev"
  argv = ["--run", smoke_run["run_dir"], "--stage", "awac_final", f"--out={out}"]
  assert eval_checkpoint.main([*argv, "--arl", "--executors", "chunkflow", "cf:blend", "none"]) == 0
  table = fileio.read_json(out.with_suffix(".json"))["table"]
  assert all(row["arl"] > 0 for row in table.values())  # --arl: seconds per executed action
  assert "ARL" in out.with_suffix(".md").read_text()

  def same(row, want):  # every metric of the run's row but the timed ones (ARL)
    keys = [k for k in want if not k.startswith("arl")]
    assert keys and {k: row[k] for k in keys} == {k: want[k] for k in keys}

  for name in ("chunkflow", "cf"):
    same(table[name], smoke_run["results"]["chunkflow"])
  same(table["none"], smoke_run["results"]["none"])
  with pytest.raises(SystemExit):
    eval_checkpoint.main([*argv, "--executors", "nope"])
  # --sample executes the policy's samples: the same episodes, other actions.
  assert eval_checkpoint.main([*argv, "--executors", "chunkflow", "--sample"]) == 0
  sampled = fileio.read_json(out.with_suffix(".json"))
  assert sampled["config"]["deterministic"] is False
  assert sampled["table"]["chunkflow"]["msd1"] != table["chunkflow"]["msd1"]
  assert "arl" not in sampled["table"]["chunkflow"]  # timed only when asked
  # --flow-deterministic names a flow head's chunk: refused for this Gaussian run, one line.
  assert eval_checkpoint.main([*argv, "--flow-deterministic", "mean"]) == 2
  assert "flow_deterministic='mean' needs a flow policy; this run has the gaussian head" in (
    capsys.readouterr().err
  )


def test_sigterm_and_sigint_save_stop_in_one_line_and_resume_to_the_same_metrics(
  smoke_run, tmp_path
):
  # A preempted run (SIGTERM during BC) and a Ctrl-C (SIGINT during AWAC) each finish the
  # update in flight, save a checkpoint of where they are, print one line naming it and the
  # resume command, and exit 75; resumed, the run ends with the uninterrupted run's metrics.
  import signal  # pylint: disable=import-outside-toplevel
  import threading  # pylint: disable=import-outside-toplevel

  out = tmp_path / "stopped"
  env = _cli_env(PYTHONUNBUFFERED="1")
  argv = _smoke_argv(smoke_run, out)
  stops = []
  for marker, sig in (("bc step 300", signal.SIGTERM), ("awac", signal.SIGINT)):
    cmd = argv + (["--resume"] if (out / "config.json").is_file() else [])
    proc = subprocess.Popen(
      cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    seen = []
    for line in proc.stdout:
      seen.append(line)
      if marker in line:
        break
    proc.send_signal(sig)
    rest: list[str] = []
    reader = threading.Thread(target=rest.extend, args=(proc.stdout,), daemon=True)
    reader.start()
    proc.wait(timeout=600)
    reader.join(timeout=60)
    text = "".join(seen + rest)
    stopped = [line for line in text.splitlines() if line.startswith("stopped:")]
    stops.append((sig.name, proc.returncode, stopped))
    assert proc.returncode == 75, (stops, text[-3000:])
    assert len(stopped) == 1 and "Traceback" not in text, text[-3000:]
    assert f"interrupted by {sig.name}" in stopped[0], stopped
    assert f"python -m cfjax.train --out={out} --resume" in stopped[0], stopped
    if sig == signal.SIGTERM:  # it landed inside BC: the checkpoint of the step it names exists
      step = int(stopped[0].split("saved BC step ")[1].split(" ")[0])
      assert 300 <= step < 1000 and step % 50 == 0, stops
      assert (out / "checkpoints" / "bc" / str(step)).is_dir(), stops
  done = subprocess.run(
    argv + ["--resume"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900
  )
  assert done.returncode == 0, (stops, done.stdout[-2000:], done.stderr[-2000:])
  _assert_the_smoke_run_s_metrics(smoke_run, out, stops)
