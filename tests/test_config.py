"""cfjax.config: presets, the builders, seed streams, env options and the defaults table."""

from __future__ import annotations

import json
import pathlib

import cfjax  # noqa: F401
import jax
import numpy as np
import pytest

import envs
from cfjax import config as config_lib
from cfjax import defaults_table
from cfjax import executors as executors_lib
from cfjax import plan as plan_lib
from cfjax import errors, flags, presets, run_start, train
from cfjax import run_env

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_resolve_is_what_the_cli_builds():
  flags = [
    "--preset=smoke",
    "--chunk-len=12",
    "--overlap=4",
    "--bc-steps=7",
    "--env-options",
    "obs_noise=0.01",
  ]
  cli, given = train.parse_args(flags)
  api = config_lib.resolve(
    "smoke", chunk_len=12, overlap=4, bc_steps=7, env_options="obs_noise=0.01"
  )
  assert api == cli
  assert given == {"preset", "chunk_len", "overlap", "bc_steps", "env_options"}
  # The preset's sizes apply unless given; defaults otherwise.
  assert api.num_demos == presets.PRESETS["smoke"]["num_demos"]
  assert api.history_len == config_lib.TrainConfig().history_len


def test_resolve_refuses_unknown_fields_and_presets():
  with pytest.raises(ValueError, match=r"unknown TrainConfig field\(s\) \['chunk_length'\]"):
    config_lib.resolve("cpu", chunk_length=10)
  with pytest.raises(ValueError, match="preset must be one of"):
    config_lib.resolve("laptop")


def test_seed_streams_are_the_fixed_fold_ins():
  # The numbers are part of every run's identity: changing one changes every result.
  for name, number in (("demos", 1), ("bc_init", 2), ("bc", 3), ("awac", 4)):
    want = jax.random.fold_in(jax.random.PRNGKey(5), number)
    np.testing.assert_array_equal(plan_lib.stream_key(5, name), want)
  assert plan_lib.eval_seed(5) == 5 + 1_000_003
  with pytest.raises(ValueError, match="unknown seed stream 'eval'"):
    plan_lib.stream_key(0, "eval")


def test_the_plan_resolves_every_stage_and_key_once():
  c = config_lib.resolve(
    "smoke", seed=7, eval_executors="chunkflow,none", eval_jitter=20.0, delay=1, eval_delay=0
  )
  plan = config_lib.plan(c, backend="cpu")
  stream = {name: plan_lib.stream_key(7, name) for name in plan_lib.STREAMS}
  # The keys each stage draws: the named streams and the named in-stream offsets (the AWAC
  # updates' 10_000 + iteration is the key every earlier run used).
  np.testing.assert_array_equal(plan.demos.key, stream["demos"])
  np.testing.assert_array_equal(plan.bc.init_key, stream["bc_init"])
  np.testing.assert_array_equal(plan.bc.update_key(300), jax.random.fold_in(stream["bc"], 300))
  np.testing.assert_array_equal(plan.bc.fit_key, stream["bc_fit"])
  np.testing.assert_array_equal(plan.awac.init_key(), jax.random.fold_in(stream["awac"], 0))
  np.testing.assert_array_equal(plan.awac.collect_key(2), jax.random.fold_in(stream["awac"], 2))
  np.testing.assert_array_equal(plan.awac.update_key(2), jax.random.fold_in(stream["awac"], 10_002))
  assert plan.eval.seed == plan.bc_eval.seed == 7 + 1_000_003
  # Each stage's part carries the config's values.
  assert plan.bc.config == config_lib.bc_config(c) and plan.bc.steps == c.bc_steps
  assert plan.awac.config == config_lib.awac_config(c) and plan.awac.iterations == c.awac_iters
  assert plan.awac.executor.spec.d == 1  # AWAC rolls out at the run's own delay
  assert list(plan.eval.executors) == ["chunkflow", "none"] and plan.eval.jitter == 20.0
  assert plan.eval.executors["chunkflow"].spec.d == 0  # --eval-delay
  assert list(plan.bc_eval.executors) == ["chunkflow"]
  assert plan.loop == plan.eval.loop == plan.awac.loop == "host" and plan.demos.loop == "host"
  assert config_lib.plan(c, backend="gpu").demos.loop == "scan"
  with pytest.raises(ValueError, match="unknown step offset"):
    plan_lib.step_key(stream["bc"], "bc/other", 0)


def test_builders_carry_the_run_config():
  c = config_lib.resolve(
    "smoke", bc_lr=2e-3, w_max=7.0, hist_drop=0.3, history_len=2, alpha_warmup=-1
  )
  assert config_lib.bc_config(c).learning_rate == 2e-3
  assert config_lib.bc_config(c).history.q == 0.3
  assert config_lib.bc_config(c).history.warmup_steps == c.bc_steps // 5  # -1: 20%
  assert config_lib.awac_config(c).loss.w_max == 7.0
  assert config_lib.network_config(c).p == 2
  ex = executors_lib.build(c, ["chunkflow", "none"])
  assert ex["chunkflow"].blend_against == c.blend_against
  assert ex["none"].spec.O == 0


def test_env_options_parse_and_reach_the_env():
  assert envs.parse_options("obs_noise=0.01, home_tcp=(0.3,0,0.25),dense_reward=True") == {
    "obs_noise": 0.01,
    "home_tcp": (0.3, 0, 0.25),
    "dense_reward": True,
  }
  assert envs.parse_options(["push_step=8", "push_distance=0.02"]) == {
    "push_step": 8,
    "push_distance": 0.02,
  }
  c = config_lib.resolve("smoke", env="arm_reach", env_options="obs_noise=0.02")
  assert run_env.options(c) == {"obs_noise": 0.02}
  assert run_env.make(c).config.obs_noise == 0.02
  assert run_env.make(c, obs_noise=0.0).config.obs_noise == 0.0  # extra wins


def test_bad_env_options_are_refused_before_the_run_folder_is_written(tmp_path):
  with pytest.raises(ValueError, match=r"env option 'obs_noise' must look like NAME=VALUE"):
    config_lib.resolve("smoke", env_options="obs_noise")
  for options, named in (("obs_nois=0.1", "obs_nois"), ("timestep=0.003", "timestep")):
    c = config_lib.resolve("smoke", env="arm_reach", env_options=options, out=str(tmp_path / "run"))
    with pytest.raises(errors.RunConfigError, match=named):
      run_start.prepare_run_dir(c)
    assert not (tmp_path / "run").exists()


def test_env_options_are_stored_and_restored_on_resume(tmp_path):
  base = ["--preset=smoke", "--env=arm_reach", f"--out={tmp_path / 'run'}"]
  config, given = train.parse_args([*base, "--env-options=obs_noise=0.01"])
  run_dir, _ = run_start.prepare_run_dir(config, given)
  stored = json.loads((run_dir / "config.json").read_text())
  # Stored with the physics the run steps ("auto" resolved: C MuJoCo on this CPU).
  assert stored["env_options"] == "obs_noise=0.01,physics=mujoco"
  config, given = train.parse_args([*base, "--resume"])
  _, resumed = run_start.prepare_run_dir(config, given)
  assert resumed.env_options == "obs_noise=0.01,physics=mujoco"
  # Giving the same options again on resume is no conflict.
  config, given = train.parse_args([*base, "--resume", "--env-options=obs_noise=0.01"])
  assert run_start.prepare_run_dir(config, given)[1].env_options == stored["env_options"]
  config, given = train.parse_args([*base, "--resume", "--env-options=obs_noise=0.05"])
  with pytest.raises(errors.RunConfigError, match="--env_options=obs_noise=0.05|env-options"):
    run_start.prepare_run_dir(config, given)


def test_docs_defaults_table_is_the_code_s():
  text = (ROOT / "docs" / "design.md").read_text(encoding="utf-8")
  assert defaults_table.defaults_table() in text, (
    "docs/design.md §9 is stale: paste the output of `python -m cfjax.defaults_table`"
  )
  # Every field has a row.
  for field in config_lib.TrainConfig.__dataclass_fields__:
    assert f"| `{flags.flag_name(field)}` |" in text


def test_eval_delay_and_filters_build_the_evaluated_executors():
  c = config_lib.resolve(
    "smoke", eval_delay=2, eval_jitter=50.0, eval_executors="chunkflow,none,savgol,butterworth"
  )
  ex = executors_lib.build(c)
  assert ex["chunkflow"].spec.d == 2 and ex["none"].spec.d == 0  # O = 0 keeps d = 0
  assert ex["savgol"].name == "latest" and ex["savgol"].post_filter.name == "savgol"
  assert ex["butterworth"].post_filter.a  # IIR
  # Training keeps the run's own delay (AWAC rollouts pass it explicitly).
  assert executors_lib.build(c, ["chunkflow"], delay=c.delay)["chunkflow"].spec.d == c.delay
  for bad, match in ((3, "--eval-delay=3"), (-2, "--eval-delay must be an int >= -1")):
    with pytest.raises(ValueError, match=match):
      config_lib.resolve("smoke", eval_delay=bad)
  with pytest.raises(ValueError, match="--eval_jitter must be|--eval-jitter must be"):
    config_lib.resolve("smoke", eval_jitter=-1.0)
  assert "eval_jitter" in config_lib.RESUME_MAY_CHANGE


def test_flow_head_options_are_checked_against_the_head_and_the_chunk():
  with pytest.raises(
    ValueError, match="--rtc-train-delay=2 .* needs --policy-head=flow, got gaussian"
  ):
    config_lib.resolve("smoke", rtc_train_delay=2)
  with pytest.raises(ValueError, match="--rtc-train-delay=10 must be < --chunk-len=10"):
    config_lib.resolve("smoke", policy_head="flow", rtc_train_delay=10, awac_iters=0)
  with pytest.raises(ValueError, match="--flow-output=velocity with --awac-iters=1"):
    config_lib.resolve("smoke", policy_head="flow", flow_output="velocity")
  c = config_lib.resolve("smoke", policy_head="flow", rtc_train_delay=2)
  assert config_lib.bc_config(c).rtc_train_delay == 2
  assert config_lib.network_config(c).flow_output == "clean"
