"""Tests for cfjax.checkpoint: round trips, keep policy, atomicity, refusals."""

import functools
import glob
import logging
import os
import pathlib
import re
import signal
import subprocess
import sys
import textwrap
import time

import cfjax  # noqa: F401  (XLA flags before jax)
from dataclasses import replace as dataclasses_replace
from cfjax import checkpoint as ck
from cfjax.chunking import ChunkSpec

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from absl import logging as absl_logging

REPO = pathlib.Path(__file__).resolve().parents[1]


@functools.partial(jax.jit, static_argnums=0)
def _arrays(action_size, seed):
  """Flax params and an adam state after one update (one compile per action size)."""
  params = nn.Dense(action_size).init(jax.random.key(seed), jnp.ones((1, 3)))
  tx = optax.adam(1e-2)
  opt_state = tx.init(params)
  grads = jax.tree.map(jnp.ones_like, params)
  _, opt_state = tx.update(grads, opt_state, params)
  return params, opt_state


def _state(action_size=2, seed=0):
  """A tiny train state: flax params, adam state, keys, python and numpy scalars."""
  params, opt_state = _arrays(action_size, jnp.int32(seed))
  return {
    "params": params,
    "opt_state": opt_state,
    "key": jax.random.key(seed + 1),  # typed key
    "raw_key": jax.random.PRNGKey(seed + 2),  # uint32[2] key data
    "step": 7,  # python int
    "alpha": 0.25,  # python float
    "ema_decay": jnp.float32(0.99),  # 0-d jax array
    "count": np.int32(3),  # numpy scalar
  }


def _meta(env="arm_reach", action_size=2, spec=None, hidden=(8, 8)):
  spec = ChunkSpec(10, 8) if spec is None else spec
  return ck.make_meta(
    env=env,
    observation_size=5,
    action_size=action_size,
    spec=spec,
    history_length=4,
    network={"hidden": hidden, "head": "gaussian"},
    run_config={"seed": 0, "lr": 1e-3, "stages": ["bc", "awac"]},
  )


def _assert_trees_equal(a, b):
  leaves_a, def_a = jax.tree_util.tree_flatten(a)
  leaves_b, def_b = jax.tree_util.tree_flatten(b)
  assert def_a == def_b
  for x, y in zip(leaves_a, leaves_b):
    if jax.dtypes.issubdtype(getattr(x, "dtype", np.float32), jax.dtypes.prng_key):
      assert x.dtype == y.dtype
      x, y = jax.random.key_data(x), jax.random.key_data(y)
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.fixture(scope="module")
def state():
  return _state()


@pytest.fixture
def run(tmp_path):
  manager = ck.open_run_checkpoints(tmp_path / "run", max_to_keep=2)
  yield manager
  ck.close(manager)


def test_round_trip_across_restart(tmp_path, state):
  meta = _meta()
  with ck.open_run_checkpoints(tmp_path, max_to_keep=3) as manager:
    step_dir = ck.save(manager, 100, stage="bc", state_pytree=state, meta=meta)
  assert step_dir == tmp_path / "checkpoints" / "bc" / "100"
  # A fresh manager, as after a restart.
  manager = ck.open_run_checkpoints(tmp_path, create=False)
  step, stored = ck.latest(manager)
  assert step == 100
  assert stored == {**meta, "stage": "bc", "step": 100, "cfjax_version": cfjax.__version__}
  # Restore into zeros of the same structure: every value must come from disk.
  zeros = jax.tree.map(
    lambda x: (
      x if jax.dtypes.issubdtype(getattr(x, "dtype", np.float32), jax.dtypes.prng_key) else x * 0
    ),
    state,
  )
  zeros["key"] = jax.random.key(123)
  restored, restored_meta = ck.restore(manager, 100, zeros, expect=ck.expect_from(meta))
  assert restored_meta == stored
  _assert_trees_equal(restored, state)
  # Structure and leaf types survive: optax NamedTuples, typed keys, python and numpy scalars.
  assert isinstance(restored["opt_state"][0], optax.ScaleByAdamState)
  assert int(restored["opt_state"][0].count) == 1
  assert restored["key"].dtype == state["key"].dtype
  assert type(restored["step"]) is int and restored["step"] == 7
  assert type(restored["alpha"]) is float and restored["alpha"] == 0.25
  assert isinstance(restored["count"], np.int32) and restored["count"] == 3
  assert isinstance(restored["params"]["params"]["kernel"], jax.Array)
  # An abstract target (jax.eval_shape) works too.
  abstract = jax.eval_shape(lambda: state)
  restored_abs, _ = ck.restore(manager, 100, abstract, stage="bc")
  np.testing.assert_array_equal(
    restored_abs["params"]["params"]["kernel"], state["params"]["params"]["kernel"]
  )
  np.testing.assert_array_equal(
    jax.random.key_data(restored_abs["key"]), jax.random.key_data(state["key"])
  )
  ck.close(manager)


def test_max_to_keep_and_final_stage_never_deleted(run, state):
  meta = _meta()
  for step in (10, 20, 30):
    ck.save(run, step, stage="bc", state_pytree=state, meta=meta)
  ck.save(run, 30, stage="bc_final", state_pytree=state, meta=meta)
  ck.save(run, 40, stage="bc", state_pytree=state, meta=meta)  # BC goes on: final must stay
  for step in (0, 1, 2):  # AWAC counts its own steps from 0.
    ck.save(run, step, stage="awac", state_pytree=state, meta=meta)
  assert ck.good_steps(run, "bc") == [30, 40]  # max_to_keep=2
  assert sorted(p for p in os.listdir(run.stage_dir("bc")) if p.isdigit()) == ["30", "40"]
  assert ck.good_steps(run, "bc_final") == [30]
  assert ck.good_steps(run, "awac") == [1, 2]
  assert not os.listdir(run.directory / "_trash")  # deleted, not just moved
  # The kept final checkpoint restores.
  restored, meta_final = ck.restore(run, 30, state, stage="bc_final")
  assert meta_final["stage"] == "bc_final"
  _assert_trees_equal(restored, state)


def test_latest_picks_newest_step_of_latest_stage(run, state):
  meta = _meta()
  assert ck.latest(run) is None
  assert ck.latest(run, stage="awac") is None
  for step in (5, 7):
    ck.save(run, step, stage="bc", state_pytree=state, meta=meta)
  assert ck.latest(run)[0] == 7
  ck.save(run, 7, stage="bc_final", state_pytree=state, meta=meta)
  assert ck.latest(run)[1]["stage"] == "bc_final"
  ck.save(run, 0, stage="awac", state_pytree=state, meta=meta)
  step, found = ck.latest(run)  # a later stage wins even with a smaller step number
  assert (step, found["stage"]) == (0, "awac")
  assert ck.latest(run, stage="bc")[0] == 7
  # restore() with stage=None uses that same latest stage.
  _, meta_restored = ck.restore(run, 0, state)
  assert meta_restored["stage"] == "awac"
  with pytest.raises(ValueError, match=r"no checkpoint at step 7 of stage 'awac'"):
    ck.restore(run, 7, state)


def _half_written(src: pathlib.Path, dst: pathlib.Path, drop: str):
  """Copies a good step folder and removes ``drop`` from the copy."""
  import shutil  # pylint: disable=import-outside-toplevel

  shutil.copytree(src, dst)
  target = dst / drop
  if target.is_dir():
    shutil.rmtree(target)
  else:
    target.unlink()


def test_interrupted_save_inside_orbax_keeps_previous(tmp_path, state, monkeypatch):
  """A save killed between writing and orbax's commit rename leaves the previous one usable."""
  from orbax.checkpoint._src.path import atomicity  # pylint: disable=import-outside-toplevel

  meta = _meta()
  manager = ck.open_run_checkpoints(tmp_path, max_to_keep=2)
  ck.save(manager, 1, stage="bc", state_pytree=state, meta=meta)

  async def killed_rename(*args, **kwargs):
    raise KeyboardInterrupt("simulated kill before the commit rename")

  monkeypatch.setattr(atomicity.async_path, "rename", killed_rename)
  newer = _state(seed=5)
  with pytest.raises(KeyboardInterrupt):
    ck.save(manager, 2, stage="bc", state_pytree=newer, meta=meta)
  monkeypatch.undo()
  leftovers = sorted(os.listdir(manager.stage_dir("bc")))
  assert "2" not in leftovers
  assert any(name.startswith("2.orbax-checkpoint-tmp") for name in leftovers), leftovers

  restarted = ck.open_run_checkpoints(tmp_path, max_to_keep=2)  # the restarted process
  assert ck.latest(restarted)[0] == 1
  restored, _ = ck.restore(restarted, 1, state, expect=ck.expect_from(meta))
  _assert_trees_equal(restored, state)
  # The resumed run saves step 2 again over the leftover.
  ck.save(restarted, 2, stage="bc", state_pytree=newer, meta=meta)
  assert ck.good_steps(restarted, "bc") == [1, 2]
  _assert_trees_equal(ck.restore(restarted, 2, state)[0], newer)
  ck.close(restarted)


@pytest.mark.parametrize(
  "error,reason",
  [
    (
      ValueError(
        'RESOURCE_EXHAUSTED: Error writing local file "x/_sharding": Failed to write 4837 '
        "bytes to file 17: No space left on device [os_error_code='28']"
      ),
      "no space left on the device",
    ),
    (PermissionError(13, "Permission denied", "x"), "permission denied"),
  ],
)
def test_a_failed_write_is_one_error_removes_the_half_made_step_and_keeps_the_rest(
  tmp_path, state, monkeypatch, error, reason
):
  # Orbax reports a full disk as a ValueError from TensorStore (what a 300 kB tmpfs gave).
  from cfjax import errors  # pylint: disable=import-outside-toplevel

  meta = _meta()
  manager = ck.open_run_checkpoints(tmp_path, max_to_keep=2)
  ck.save(manager, 1, stage="bc", state_pytree=state, meta=meta)
  orbax = manager.orbax_manager("bc")

  def full(step, *args, **kwargs):
    (manager.stage_dir("bc") / f"{step}.orbax-checkpoint-tmp").mkdir()
    raise error

  monkeypatch.setattr(orbax, "save", full)
  with pytest.raises(errors.WriteError) as info:
    ck.save(manager, 2, stage="bc", state_pytree=_state(seed=5), meta=meta)
  message = str(info.value)
  assert "\n" not in message and reason in message and str(manager.stage_dir("bc")) in message
  assert "--resume" in message
  monkeypatch.undo()
  assert sorted(os.listdir(manager.stage_dir("bc"))) == ["1"]  # the half-made step is gone
  _assert_trees_equal(ck.restore(manager, 1, state, expect=ck.expect_from(meta))[0], state)
  monkeypatch.setattr(orbax, "save", lambda *a, **k: (_ for _ in ()).throw(KeyError("other")))
  with pytest.raises(KeyError):  # any other error is not dressed up as a write failure
    ck.save(manager, 3, stage="bc", state_pytree=state, meta=meta)
  monkeypatch.undo()
  ck.close(manager)


def test_a_save_the_disk_has_no_room_for_is_refused_before_orbax_starts(
  tmp_path, state, monkeypatch
):
  import collections  # pylint: disable=import-outside-toplevel

  from cfjax import errors  # pylint: disable=import-outside-toplevel

  manager = ck.open_run_checkpoints(tmp_path, max_to_keep=2)
  usage = collections.namedtuple("usage", "total used free")
  monkeypatch.setattr(ck.shutil, "disk_usage", lambda path: usage(10**6, 10**6 - 1000, 1000))
  with pytest.raises(errors.WriteError, match=r"no space left.*MB are free.*--resume"):
    ck.save(manager, 1, stage="bc", state_pytree=state, meta=_meta())
  assert not any(manager.stage_dir("bc").iterdir())  # nothing was started
  ck.close(manager)


@pytest.mark.parametrize("drop", ["commit_success.txt", "state", "meta/metadata"])
def test_incomplete_step_folder_is_ignored_and_replaced(run, state, drop):
  meta = _meta()
  ck.save(run, 1, stage="bc", state_pytree=state, meta=meta)
  good = run.step_dir("bc", 1)
  # A leftover orbax tmp folder and a half-written step folder (as after a crash or power loss).
  _half_written(good, run.stage_dir("bc") / "3.orbax-checkpoint-tmp", "commit_success.txt")
  _half_written(good, run.step_dir("bc", 2), drop)
  assert ck.latest(run) == (
    1,
    {**meta, "stage": "bc", "step": 1, "cfjax_version": cfjax.__version__},
  )
  assert ck.good_steps(run, "bc") == [1]
  with pytest.raises(ck.CheckpointCorruptError, match=str(run.step_dir("bc", 2))):
    ck.restore(run, 2, state, stage="bc")
  _assert_trees_equal(ck.restore(run, 1, state)[0], state)
  # Resuming from step 1 and saving step 2 moves the broken folder aside instead of failing.
  newer = _state(seed=9)
  ck.save(run, 2, stage="bc", state_pytree=newer, meta=meta)
  assert ck.latest(run)[0] == 2
  _assert_trees_equal(ck.restore(run, 2, state)[0], newer)
  assert len(os.listdir(run.directory / "_quarantine")) == 1


_KILLED_CHILD = textwrap.dedent("""
    import sys
    import numpy as np
    from cfjax import checkpoint as ck
    from cfjax.chunking import ChunkSpec
    run_dir = sys.argv[1]
    meta = ck.make_meta(env="arm_reach", observation_size=5, action_size=2,
                        spec=ChunkSpec(10, 8), history_length=4, network={}, run_config={})
    manager = ck.open_run_checkpoints(run_dir, max_to_keep=3)
    for step in range(1, 10_000):
      state = {"w": np.full((64, 256), float(step), np.float32), "step": step}
      ck.save(manager, step, stage="bc", state_pytree=state, meta=meta)
      print(step, flush=True)
""")


def test_sigkilled_trainer_leaves_last_returned_save_loadable(tmp_path):
  """SIGKILL a process that saves in a loop: every save that returned must still restore."""
  script = tmp_path / "child.py"
  script.write_text(_KILLED_CHILD)
  env = dict(os.environ, PYTHONPATH=str(REPO), JAX_PLATFORMS="cpu")
  proc = subprocess.Popen(
    [sys.executable, str(script), str(tmp_path / "run")],
    env=env,
    stdout=subprocess.PIPE,
    stderr=subprocess.DEVNULL,
    text=True,
  )
  returned = 0
  try:
    deadline = time.time() + 60
    while returned < 2 and time.time() < deadline:
      line = proc.stdout.readline()
      if not line:
        break
      returned = int(line)
    time.sleep(0.013)  # land somewhere inside a later save
    os.kill(proc.pid, signal.SIGKILL)
    returned = max([returned] + [int(line) for line in proc.stdout.read().split()])
  finally:
    proc.kill()
    proc.wait()
  assert returned >= 2, "the child never got going"
  manager = ck.open_run_checkpoints(tmp_path / "run")
  step, _ = ck.latest(manager)
  assert step >= returned
  target = {"w": np.zeros((64, 256), np.float32), "step": 0}
  for good in ck.good_steps(manager, "bc"):
    restored, meta = ck.restore(manager, good, target, stage="bc")
    assert meta["step"] == good and restored["step"] == good
    np.testing.assert_array_equal(restored["w"], np.full((64, 256), float(good), np.float32))
  ck.close(manager)


def test_mismatch_refusal_names_each_field(run, state):
  meta = _meta()
  ck.save(run, 4, stage="bc", state_pytree=state, meta=meta)
  this_run = ck.expect_from(_meta(env="arm_insert", action_size=3, spec=ChunkSpec(10, 6, 2)))
  with pytest.raises(ck.CheckpointMismatchError) as info:
    ck.restore(run, 4, state, expect=this_run)
  err = info.value
  assert isinstance(err, ValueError)
  assert err.path == run.step_dir("bc", 4)
  # Stored chunk {L: 10, O: 8, d: 0} vs expected {L: 10, O: 6, d: 2}: O and d differ, L agrees.
  assert err.differences == (
    "checkpoint was written for env='arm_reach', this run is env='arm_insert'",
    "checkpoint was written for action_size=2, this run is action_size=3",
    "checkpoint was written for chunk.O=8, this run is chunk.O=6",
    "checkpoint was written for chunk.d=0, this run is chunk.d=2",
  )
  assert "checkpoint was written for env='arm_reach', this run is env='arm_insert'" in str(err)
  # Nested network config, a ChunkSpec given directly, fields absent from the checkpoint.
  with pytest.raises(
    ck.CheckpointMismatchError,
    match=re.escape(
      "checkpoint was written for network.hidden=[8, 8], this run is network.hidden=[16, 16]"
    ),
  ):
    ck.restore(run, 4, state, expect={"network": {"hidden": (16, 16), "head": "gaussian"}})
  with pytest.raises(ck.CheckpointMismatchError, match="checkpoint has no reward_shaping"):
    ck.restore(run, 4, state, expect={"reward_shaping": True})
  with pytest.raises(ck.CheckpointMismatchError, match="history_length=4, this run is "):
    ck.restore(run, 4, state, expect={"history_length": 5})
  # Matching expectations (ChunkSpec and tuples normalised like the stored JSON) pass.
  ck.restore(
    run,
    4,
    state,
    expect={
      "chunk": ChunkSpec(10, 8, 0),
      "env": "arm_reach",
      "network": {"hidden": (8, 8), "head": "gaussian"},
    },
  )


def test_a_checkpoint_written_before_a_network_field_matches_as_the_run_reads_it(run, state):
  from cfjax import networks, pipeline

  net = networks.NetworkConfig(L=10, p=4, head="flow", flow_time_input="chunk")
  stored = net.to_dict()
  del stored["flow_deterministic"]  # written before the field
  meta = {**_meta(), "network": stored}
  ck.save(run, 4, stage="bc", state_pytree=state, meta=meta)
  older = dataclasses_replace(net, flow_deterministic="ode")  # what this run reads it as
  expect = ck.expect_from({**meta, "network": older.to_dict()})
  with pytest.raises(ck.CheckpointMismatchError, match="checkpoint has no network.flow_determ"):
    ck.restore(run, 4, state, expect=expect)
  read = pipeline.stored_meta_as_read
  restored, got = ck.restore(run, 4, state, expect=expect, read_meta=read)
  assert got["network"] == stored  # the meta returned is the stored one
  assert ck.restore_latest(run, state, expect=expect, read_meta=read)[0] == 4
  # Read as the present default it would not match what the run reads it as.
  with pytest.raises(ck.CheckpointMismatchError, match="flow_deterministic='mean'"):
    ck.restore(
      run, 4, state, expect=ck.expect_from({**meta, "network": net.to_dict()}), read_meta=read
    )


def test_shape_mismatch_names_leaf_and_shapes(run, state):
  ck.save(run, 1, stage="bc", state_pytree=state, meta=_meta())
  other = _state(action_size=3)  # Dense(3) instead of Dense(2): kernel [3, 3], bias [3]
  with pytest.raises(ck.CheckpointMismatchError) as info:
    ck.restore(run, 1, other)
  text = str(info.value)
  assert (
    "leaf ['params']['params']['kernel']: checkpoint has shape (3, 2) (float32), target "
    "has shape (3, 3) (float32)"
  ) in text
  assert "leaf ['opt_state'][0].mu['params']['bias']: checkpoint has shape (2,)" in text
  # Structure differences are named too.
  missing = dict(state)
  del missing["alpha"]
  with pytest.raises(
    ck.CheckpointMismatchError,
    match=re.escape("leaf ['alpha'] (float64[]) is in the checkpoint but not in the target"),
  ):
    ck.restore(run, 1, missing)
  # A typed key does not restore into raw key data.
  swapped = dict(state, key=jax.random.PRNGKey(0))
  with pytest.raises(
    ck.CheckpointMismatchError,
    match=re.escape(
      "leaf ['key']: checkpoint has shape () (key<fry>), target has shape (2,) (uint32)"
    ),
  ):
    ck.restore(run, 1, swapped)


def _garble(path):
  with open(path, "wb") as f:
    f.write(b"\x00not an orbax file\xff" * 4)


# A failed orbax read leaves a tensorstore callback aimed at orbax's closed event loop.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_corrupt_files_raise_corrupt_error_naming_path(tmp_path, state):
  meta = _meta()
  run = ck.open_run_checkpoints(tmp_path, max_to_keep=3)
  for step in (1, 2, 3):
    ck.save(run, step, stage="bc", state_pytree=_state(seed=step), meta=meta)
  # Step 3: garbled array data (found only when reading the arrays).
  for path in glob.glob(str(run.step_dir("bc", 3) / "state" / "d" / "*")):
    _garble(path)
  # Step 2: garbled meta JSON (found by latest(), which skips it).
  _garble(run.step_dir("bc", 2) / "meta" / "metadata")
  with pytest.raises(ck.CheckpointCorruptError) as info:
    ck.restore(run, 3, state)
  assert isinstance(info.value, ValueError)
  assert str(run.step_dir("bc", 3)) in str(info.value)
  assert "state unreadable" in str(info.value)
  with pytest.raises(
    ck.CheckpointCorruptError,
    match=re.escape(f"{run.step_dir('bc', 2)} is corrupt or incomplete: meta/layout unreadable"),
  ):
    ck.restore(run, 2, state)
  assert ck.good_steps(run, "bc") == [1, 3]
  # restore_latest walks back past both to step 1.
  step, restored, found = ck.restore_latest(run, state, expect=ck.expect_from(meta))
  assert step == 1 and found["step"] == 1
  _assert_trees_equal(restored, _state(seed=1))
  # The run resumed from step 1 saves step 3 again: the garbled step 3 was moved aside (it
  # used to be refused as "already has a good checkpoint at step 3", on every resume).
  assert ck.good_steps(run, "bc") == [1]
  assert any(
    p.name.startswith("bc-3-") for p in (tmp_path / "checkpoints" / "_quarantine").iterdir()
  )
  ck.save(run, 3, stage="bc", state_pytree=_state(seed=5), meta=meta)
  step, restored, _ = ck.restore_latest(run, state, expect=ck.expect_from(meta))
  assert step == 3
  _assert_trees_equal(restored, _state(seed=5))
  ck.close(run)


def test_orbax_info_logging_is_filtered(tmp_path, state, caplog):
  old = absl_logging.get_verbosity()
  absl_logging.set_verbosity(absl_logging.INFO)  # what an absl.app trainer would run with
  try:
    with caplog.at_level(logging.INFO):
      manager = ck.open_run_checkpoints(tmp_path)
      ck.save(manager, 1, stage="bc", state_pytree=state, meta=_meta())
      ck.restore(manager, 1, state)
      absl_logging.info("trainer's own absl line")
    orbax_lines = [r for r in caplog.records if "/orbax/" in r.pathname.replace("\\", "/")]
    assert not [r for r in orbax_lines if r.levelno < logging.WARNING]
    assert "trainer's own absl line" in caplog.text  # other absl INFO still shows
    # The threshold can be lowered to see orbax's chatter again.
    ck.set_orbax_log_level(logging.INFO)
    caplog.clear()
    with caplog.at_level(logging.INFO):
      ck.save(manager, 2, stage="bc", state_pytree=state, meta=_meta())
    assert any("/orbax/" in r.pathname.replace("\\", "/") for r in caplog.records)
  finally:
    ck.set_orbax_log_level(logging.WARNING)
    absl_logging.set_verbosity(old)
  ck.close(manager)


def test_bad_input_is_refused(run, state):
  meta = _meta()
  with pytest.raises(ValueError, match=r"stage must be one of \('bc', 'bc_final', 'awac'"):
    ck.save(run, 1, stage="ppo", state_pytree=state, meta=meta)
  with pytest.raises(ValueError, match=r"meta lacks required fields \['chunk'"):
    ck.save(
      run, 1, stage="bc", state_pytree=state, meta={k: v for k, v in meta.items() if k != "chunk"}
    )
  with pytest.raises(ValueError, match=r"leaf \['apply_fn'\] is a function"):
    ck.save(run, 1, stage="bc", state_pytree={**state, "apply_fn": lambda x: x}, meta=meta)
  with pytest.raises(ValueError, match=r"contradicts the saved stage='bc'"):
    ck.save(run, 1, stage="bc", state_pytree=state, meta={**meta, "stage": "awac"})
  with pytest.raises(ValueError, match=r"step must be an int >= 0, got -1"):
    ck.save(run, -1, stage="bc", state_pytree=state, meta=meta)
  ck.save(run, 5, stage="bc", state_pytree=state, meta=meta)
  with pytest.raises(ValueError, match=r"already has a good checkpoint at step 5"):
    ck.save(run, 3, stage="bc", state_pytree=state, meta=meta)
  with pytest.raises(ValueError, match=r"max_to_keep must be an int >= 1, got 0"):
    ck.open_run_checkpoints(run.run_dir, max_to_keep=0)
  with pytest.raises(ValueError, match=r"stage names must match"):
    ck.open_run_checkpoints(run.run_dir, stages=("bc", "Final"))
  with pytest.raises(FileNotFoundError):
    ck.open_run_checkpoints(run.run_dir / "nope", create=False)
  with pytest.raises(ValueError, match=r"spec must be a ChunkSpec or a mapping"):
    ck.make_meta(
      env="arm_reach",
      observation_size=5,
      action_size=2,
      spec=(10, 8),
      history_length=4,
      network={},
      run_config={},
    )
