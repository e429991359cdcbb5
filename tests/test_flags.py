"""cfjax.flags: a flag's range, choices and resume policy live in its field."""

from __future__ import annotations

import dataclasses

import pytest

from cfjax import config as config_lib
from cfjax import flags


def test_every_numeric_flag_has_a_range_and_every_flag_a_policy():
  for field in dataclasses.fields(config_lib.TrainConfig):
    meta = field.metadata
    assert meta["help"] and meta["resume"] in flags.RESUME_POLICIES, field.name
    if field.type in ("float", "int"):
      assert isinstance(meta["range"], flags.Range), field.name


def test_a_numeric_flag_without_a_range_is_an_import_error():
  with pytest.raises(TypeError, match="Demo.rate is a float flag without a range"):

    @flags.check_fields
    @dataclasses.dataclass(frozen=True)
    class Demo:  # pylint: disable=unused-variable
      rate: float = flags.flag_field("a rate", 0.5)

  with pytest.raises(TypeError, match="Demo.size must be declared with cfjax.flags.flag_field"):

    @flags.check_fields
    @dataclasses.dataclass(frozen=True)
    class Demo:  # pylint: disable=function-redefined,unused-variable
      size: int = 3


def test_a_new_flag_is_one_field():
  @flags.check_fields
  @dataclasses.dataclass(frozen=True)
  class Demo:
    rate: float = flags.flag_field("a rate", 0.5, range=flags.Range(0, 1, low_open=True))
    mode: str = flags.flag_field("a mode", "a", choices=("a", "b"), resume=flags.MAY_CHANGE)
    count: int = flags.flag_field("a count", 1, range=flags.AT_LEAST_ONE, hint="per episode")

  flags.check_ranges(Demo())
  for bad, message in (
    (dict(rate=0.0), "--rate must be a finite number in (0, 1], got 0.0"),
    (dict(rate=float("nan")), "--rate must be a finite number in (0, 1], got nan"),
    (dict(rate=True), "--rate must be a finite number in (0, 1], got True"),
    (dict(mode="c"), "--mode must be one of ('a', 'b'), got 'c'"),
    (dict(count=0), "--count must be an int >= 1 (per episode), got 0"),
    (dict(count=1.0), "--count must be an int >= 1 (per episode), got 1.0"),
  ):
    with pytest.raises(ValueError) as info:
      flags.check_ranges(Demo(**bad))
    assert str(info.value) == message
  assert flags.names_with(Demo, flags.MAY_CHANGE) == ("mode",)
  with pytest.raises(ValueError, match="not one of its choices"):
    flags.flag_field("x", "z", choices=("a",))


def test_the_resume_lists_come_from_the_fields():
  assert set(config_lib.RUN_LOCATION) == {"out", "resume"}
  assert {"eval_envs", "eval_executors", "video", "devices"} <= set(config_lib.RESUME_MAY_CHANGE)
  assert not {"bc_steps", "lambda_b", "seed", "env"} & set(config_lib.RESUME_MAY_CHANGE)


def test_range_texts():
  assert flags.UNIT.text() == "a finite number in [0, 1]"
  assert flags.Range(high=0, high_open=True).text("an int") == "an int < 0"
  assert flags.ANY.text() == "a finite number"
  assert flags.Range(0.5, 2.5).contains(2.5) and not flags.Range(0.5, 2.5, True).contains(0.5)


def test_overrides_round_trip_through_the_cli():
  from cfjax import train  # pylint: disable=import-outside-toplevel

  overrides = {"lambda_b": 1e-4, "awac_smoothness": False, "overlap": 4, "trunk": "transformer"}
  argv = flags.as_flags(overrides)
  assert argv == [
    "--lambda-b=0.0001",
    "--awac-smoothness=false",
    "--overlap=4",
    "--trunk=transformer",
  ]
  config, given = train.parse_args(["--preset=smoke", *argv])
  assert given == {"preset", *overrides}
  assert config == config_lib.resolve("smoke", **overrides)


def test_a_stored_config_may_lack_only_the_fields_added_after_it_was_written():
  from cfjax import config as config_lib

  stored = config_lib.TrainConfig().to_dict()
  since = [f.name for f in dataclasses.fields(config_lib.TrainConfig) if f.metadata.get("since")]
  assert {"policy_head", "flow_steps", "rtc_max_guidance", "rtc_schedule", "bid_samples"} <= set(
    since
  )
  old = {k: v for k, v in stored.items() if k not in since}
  flags.check_stored(config_lib.TrainConfig, old)  # a run from before the flow head
  assert config_lib.TrainConfig(**old).policy_head == "gaussian"
  # A field whose default changed what new runs do reads as what the older runs did.
  older = flags.with_older_values(config_lib.TrainConfig, old)
  assert older["flow_time_input"] == "position" and older["policy_head"] == "gaussian"
  assert older["flow_deterministic"] == "ode"
  assert older["flow_time_zero"] == 0.0 and config_lib.TrainConfig().flow_time_zero == 0.9
  assert config_lib.TrainConfig().flow_time_input == "chunk"
  assert config_lib.TrainConfig().flow_deterministic == "mean"
  # A network field's reading of older checkpoints (NetworkConfig.from_dict) is the flag's
  # before= value, so a resumed older run builds the network its checkpoints match.
  from cfjax import networks

  shared = {f.name for f in dataclasses.fields(networks.NetworkConfig)} & set(since)
  assert {"flow_time_input", "flow_deterministic"} <= shared
  bare = networks.NetworkConfig.from_dict(
    {"L": 10, "p": 4, "hidden_sizes": [8], "head": "flow", "flow_output": "clean"}
  )
  for name in shared:
    assert getattr(bare, name) == older[name], name
  with pytest.raises(ValueError, match="needs since="):
    flags.flag_field("x", 1, range=flags.ANY, before=2)
  del old["bc_beta"]  # a field every stored config must name
  with pytest.raises(ValueError, match="missing \\['bc_beta'\\]"):
    flags.check_stored(config_lib.TrainConfig, old)
