"""A run folder under faults: one-line errors, failed starts that can be retried, --resume
that refuses conflicting flags, the run-folder lock, metrics.jsonl without repeated rows.

Everything here is cheap: run folders are prepared without training, and the CLI is run in a
fresh process only for its error paths (they stop before any MJX model is built).
"""

import json
import os
import subprocess
import sys

import cfjax  # noqa: F401
import pytest

from cfjax import errors, pipeline, run_start, train
from cfjax.logging_utils import RunLogger

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMOKE = ["--env=arm_reach", "--preset=smoke"]


def _cli(cwd, *argv):
  env = dict(
    os.environ, PYTHONPATH=os.pathsep.join(filter(None, [ROOT, os.environ.get("PYTHONPATH")]))
  )
  return subprocess.run(
    [sys.executable, "-m", "cfjax.train", *argv],
    cwd=cwd,
    env=env,
    capture_output=True,
    text=True,
    timeout=300,
    check=False,
  )


def _one_line_error(done, message):
  assert done.returncode == 2, (done.returncode, done.stderr[-2000:])
  assert "Traceback" not in done.stderr, done.stderr[-2000:]
  assert f"error: {message}" in done.stderr, done.stderr[-2000:]


@pytest.mark.parametrize(
  "case", ["unknown_env", "missing_demos", "out_is_a_file", "out_in_proc", "garbled_config"]
)
def test_cli_reports_bad_runs_in_one_line(case, tmp_path):
  # Each of these was a traceback with exit 1 when `python -m cfjax.train` ran as __main__.
  out = tmp_path / "run"
  if case == "unknown_env":
    done, message = _cli(tmp_path, "--env=nope", f"--out={out}"), "--env='nope' is not a"
  elif case == "missing_demos":
    done = _cli(tmp_path, *SMOKE, f"--out={out}", f"--demos={tmp_path / 'none.hdf5'}")
    message = "--demos="
  elif case == "out_is_a_file":
    out.write_text("not a folder")
    done, message = _cli(tmp_path, *SMOKE, f"--out={out}"), "cannot write the run folder"
  elif case == "out_in_proc":
    done = _cli(tmp_path, *SMOKE, "--out=/proc/cfjax-run")
    message = "cannot write the run folder /proc/cfjax-run"
  else:
    out.mkdir()
    (out / "config.json").write_text('{"env": "arm_reach", "seed"')  # truncated
    done = _cli(tmp_path, *SMOKE, f"--out={out}", "--resume")
    message = f"--resume: {out / 'config.json'} is not a valid run config"
  _one_line_error(done, message)
  if case in ("unknown_env", "missing_demos"):
    assert not (out / "config.json").exists()  # nothing written: a plain retry can start


def test_a_failed_start_can_be_started_again(tmp_path):
  # A folder with a config.json but no demos and no checkpoint (a start that stopped early)
  # is started over; one with demos is a run, and a plain start refuses it.
  config = train.config_from_args([*SMOKE, f"--out={tmp_path / 'run'}"])
  run_dir, _ = run_start.prepare_run_dir(config)
  run_dir2, _ = run_start.prepare_run_dir(config)
  assert run_dir2 == run_dir
  (run_dir / "demos.hdf5").write_bytes(b"")
  with pytest.raises(errors.RunFolderError, match="already holds a run"):
    run_start.prepare_run_dir(config)


@pytest.mark.parametrize(
  "change,message",
  [
    ({"hidden": 128}, '"hidden" must be a string, got 128'),
    ({"eval_executors": 5}, '"eval_executors" must be a string, got 5'),
    ({"seed": "abc"}, "\"seed\" must be an integer, got 'abc'"),
    ({"normalize": "false"}, "\"normalize\" must be true or false, got 'false'"),
    ({"awac_iters": "1"}, "\"awac_iters\" must be an integer, got '1'"),
    ({"bc_lr": True}, '"bc_lr" must be a number, got True'),
    ({"bc_steps": None}, "missing ['bc_steps']"),
    ({"colour": "red"}, "unknown ['colour']"),
    ({"bc_lr": -1.0}, "--bc-lr must be a finite number > 0, got -1.0"),
  ],
)
def test_resume_checks_the_stored_config_field_by_field(tmp_path, change, message):
  out = tmp_path / "run"
  run_start.prepare_run_dir(train.config_from_args([*SMOKE, f"--out={out}"]))
  stored = json.loads((out / "config.json").read_text())
  for key, value in change.items():
    if value is None:
      del stored[key]
    else:
      stored[key] = value
  (out / "config.json").write_text(json.dumps(stored))
  config, given = train.parse_args([*SMOKE, f"--out={out}", "--resume"])
  with pytest.raises(errors.RunFolderError) as info:
    run_start.prepare_run_dir(config, given)
  assert message in str(info.value) and "is not a valid run config" in str(info.value)
  assert "\n" not in str(info.value)


def test_resume_refuses_conflicting_flags_and_records_allowed_ones(tmp_path):
  out = tmp_path / "run"
  base = [*SMOKE, f"--out={out}"]
  run_start.prepare_run_dir(train.config_from_args(base))
  config, given = train.parse_args([*base, "--resume", "--chunk-len=12", "--hidden=64,64"])
  with pytest.raises(
    errors.RunConfigError,
    match=r"--chunk-len=12 \(the run has 10\).*"
    r"--hidden=64,64 \(the run has '128,128'\)",
  ):
    run_start.prepare_run_dir(config, given)
  # Flags that may change on resume are applied and stored; the rest stays as stored.
  config, given = train.parse_args([*base, "--resume", "--eval-envs=8", "--log-every=25"])
  _, resumed = run_start.prepare_run_dir(config, given)
  assert (resumed.eval_envs, resumed.log_every, resumed.bc_steps) == (8, 25, 1000)
  stored = json.loads((out / "config.json").read_text())
  assert (stored["eval_envs"], stored["log_every"]) == (8, 25)
  # Given flags equal to the stored ones are no conflict (the preset's own values included).
  config, given = train.parse_args([*base, "--resume", "--bc-steps=1000"])
  run_start.prepare_run_dir(config, given)


def test_run_lock_names_its_holder(tmp_path):
  with run_start.run_lock(tmp_path):
    with pytest.raises(errors.RunLockedError, match=f"PID {os.getpid()}"):
      with run_start.run_lock(tmp_path):
        pass
  with run_start.run_lock(tmp_path):  # released with its holder
    pass


def test_a_second_process_cannot_take_a_held_lock(tmp_path):
  with run_start.run_lock(tmp_path):
    code = (
      "import sys, pathlib; from cfjax import run_start, errors\n"
      "try:\n  run_start.run_lock(pathlib.Path(sys.argv[1])).__enter__()\n"
      "except errors.RunLockedError as e:\n  print(e); sys.exit(3)\n"
    )
    done = subprocess.run(
      [sys.executable, "-c", code, str(tmp_path)],
      capture_output=True,
      text=True,
      timeout=120,
      cwd=ROOT,
      check=False,
    )
    assert done.returncode == 3 and f"PID {os.getpid()}" in done.stdout, done.stderr[-1000:]


def test_metrics_rows_logged_again_after_a_resume_are_dropped(tmp_path):
  with RunLogger(tmp_path, stream=open(os.devnull, "w")) as log:  # noqa: SIM115
    for step in (50, 100, 150):
      log.scalars("bc", step, {"bc/loss": float(step)})
    log.scalars("eval_bc", 0, {"chunkflow/success": 0.5})
    assert log.drop("bc", after_step=100) == 1  # the checkpoint was at 100
    log.scalars("bc", 150, {"bc/loss": -1.0})
    log.drop("eval_bc")
    log.scalars("eval_bc", 0, {"chunkflow/success": 0.7})
  records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
  keys = [(r["stage"], r["step"]) for r in records]
  assert keys == [("bc", 50), ("bc", 100), ("bc", 150), ("eval_bc", 0)]
  assert records[2]["bc/loss"] == -1.0 and records[3]["chunkflow/success"] == 0.7


def test_a_write_failure_anywhere_in_the_run_is_one_error_line(tmp_path, monkeypatch, capsys):
  # Any OSError of a full disk (or permissions) in the stages is one line naming the file.
  import errno  # pylint: disable=import-outside-toplevel

  def full(*args):
    raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "r" / "x.json"))

  monkeypatch.setattr(pipeline, "_run_locked", full)
  assert train.main([*SMOKE, f"--out={tmp_path / 'r'}"]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert err == [
    f"error: cannot write {tmp_path / 'r' / 'x.json'}: no space left on the device; free space "
    "there (or fix its permissions), then --resume (everything already written stays)"
  ]

  def other(*args):
    raise OSError(errno.EIO, "Input/output error")

  monkeypatch.setattr(pipeline, "_run_locked", other)
  with pytest.raises(OSError):  # not a write failure of the run: not dressed up
    train.main([*SMOKE, f"--out={tmp_path / 'r2'}"])
