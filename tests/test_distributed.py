"""cfjax.distributed: meshes, batch sharding, sharded rollouts and data-parallel BC / AWAC.

Runs on the 4 host devices tests/conftest.py forces (skipped with a reason otherwise). The
rollout uses a small point-mass env written here (arm_reach's MJX step takes ~40 s to compile
per sharding on this CPU; docs/scaling.md has that check); the 4-device results are compared
with the plain 1-device calls on the same seeds. The multi-process test starts two processes
with two host devices each (jax.distributed over localhost, gloo collectives on CPU).
"""

import json
import os
import re
import socket
import subprocess
import sys

import cfjax  # noqa: F401  (XLA flags before jax)

from flax import struct
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cfjax import awac, bc, chunking, data, distributed, networks
from cfjax.data import replay as replay_lib
from cfjax.chunking import ChunkSpec
from cfjax import critics as critics_lib

NUM_DEVICES = 4
# A string condition: evaluated when the test runs, not on import (the 2-process worker below
# imports this file and must not start JAX's backend before jax.distributed.initialize).
needs_4 = pytest.mark.skipif(
  "jax.device_count() != 4",
  reason="needs exactly 4 devices (tests/conftest.py forces 4 host devices with "
  "--xla_force_host_platform_device_count=4)",
)

A, W, VOCAB, T_ENV, B = 2, 2, 5, 8, 8
SPEC = ChunkSpec(4, 2)  # S = 2


# ----------------------------------------------------------------------------------------------
# A tiny env: a point mass steered toward a random target; the instruction is random too, so
# every output of the rollout depends on the episode.


@struct.dataclass
class PointState:
  pipeline_state: jax.Array  # position [A]
  obs: jax.Array
  reward: jax.Array
  done: jax.Array
  metrics: dict
  info: dict


class PointEnv:
  observation_size = 2 * A + 1
  action_size = A
  control_hz = 10.0
  instruction_length = W
  horizon = T_ENV

  def _obs(self, pos, target, t):
    return jnp.concatenate([pos, target, jnp.asarray(t, jnp.float32)[None] / self.horizon])

  def reset(self, rng):
    key_pos, key_target, key_instr = jax.random.split(rng, 3)
    pos = jax.random.uniform(key_pos, (A,), minval=-1.0, maxval=1.0)
    target = jax.random.uniform(key_target, (A,), minval=-1.0, maxval=1.0)
    info = {
      "instruction": jax.random.randint(key_instr, (W,), 1, VOCAB),
      "success": jnp.zeros(()),
      "step": jnp.zeros((), jnp.int32),
      "target": target,
    }
    return PointState(
      pipeline_state=pos,
      obs=self._obs(pos, target, 0),
      reward=jnp.zeros(()),
      done=jnp.zeros(()),
      metrics={"dist": jnp.linalg.norm(pos - target)},
      info=info,
    )

  def step(self, state, action):
    target, t = state.info["target"], state.info["step"] + 1
    pos = state.pipeline_state + 0.3 * jnp.tanh(action)
    dist = jnp.linalg.norm(pos - target)
    success = jnp.maximum(state.info["success"], (dist < 0.4).astype(jnp.float32))
    done = jnp.maximum(success, (t >= self.horizon).astype(jnp.float32))
    info = dict(state.info, step=t, success=success)
    return PointState(
      pipeline_state=pos,
      obs=self._obs(pos, target, t),
      reward=success - state.info["success"],
      done=done,
      metrics={"dist": dist},
      info=info,
    )


def _policy():
  config = networks.NetworkConfig(L=SPEC.L, p=2, hidden_sizes=(16,))
  return networks.make_policy(config, PointEnv.observation_size, A, VOCAB)


def _rollout_fn():
  # Stochastic chunks and control jitter, so the sampling keys matter too.
  return cfjax.rollouts.make_rollout(
    PointEnv(),
    _policy(),
    chunking.make_executor("blend", SPEC),
    horizon=T_ENV,
    deterministic=False,
    jitter=40.0,
  )


def _assert_trees_close(got, want, rtol=1e-5, atol=1e-6):
  flat_got = jax.tree_util.tree_leaves_with_path(got)
  flat_want = jax.tree_util.tree_leaves(want)
  assert len(flat_got) == len(flat_want)
  for (path, g), w in zip(flat_got, flat_want):
    np.testing.assert_allclose(
      np.asarray(g), np.asarray(w), rtol=rtol, atol=atol, err_msg=jax.tree_util.keystr(path)
    )


@pytest.fixture(scope="module")
def mesh():
  return distributed.make_mesh(NUM_DEVICES)


# ----------------------------------------------------------------------------------------------
# Meshes and placement.


@needs_4
def test_make_mesh_sizes_and_errors():
  assert distributed.make_mesh().size == 4
  assert distributed.make_mesh(0).size == 4
  mesh2 = distributed.make_mesh(2, axis_name="batch")
  assert mesh2.axis_names == ("batch",)
  assert list(mesh2.devices) == jax.devices()[:2]
  with pytest.raises(
    ValueError,
    match=r"num_devices=5 requested but only 4 device\(s\) exist: "
    r"cpu:0, cpu:1, cpu:2, cpu:3",
  ):
    distributed.make_mesh(5)
  for bad in (-1, 1.5, True, "2"):
    with pytest.raises(ValueError, match="num_devices must be"):
      distributed.make_mesh(bad)


@needs_4
def test_shard_batch_puts_consecutive_rows_on_each_device(mesh):
  x = np.arange(8 * 3, dtype=np.float32).reshape(8, 3)
  tree = {"x": x, "k": np.arange(8, dtype=np.int32)}
  out = distributed.shard_batch(tree, mesh)
  # 8 rows over 4 devices: device i holds rows 2i and 2i+1.
  for leaf, host in ((out["x"], x), (out["k"], tree["k"])):
    assert distributed.is_batch_sharded(leaf, mesh)
    shards = sorted(leaf.addressable_shards, key=lambda s: s.device.id)
    assert [s.device.id for s in shards] == [0, 1, 2, 3]
    for i, shard in enumerate(shards):
      np.testing.assert_array_equal(shard.data, host[2 * i : 2 * i + 2])
  rep = distributed.replicate(tree, mesh)
  assert rep["x"].sharding.is_fully_replicated
  for shard in rep["x"].addressable_shards:
    np.testing.assert_array_equal(shard.data, x)
  np.testing.assert_array_equal(distributed.to_host(out)["x"], x)
  # shard_local_batch in one process: the same global array.
  local = distributed.shard_local_batch(tree, mesh)
  assert distributed.is_batch_sharded(local["x"], mesh)
  np.testing.assert_array_equal(np.asarray(local["x"]), x)


@needs_4
def test_shard_batch_rejects_indivisible_batch_and_scalars(mesh):
  with pytest.raises(ValueError, match="batch size 6 does not divide by the device count 4"):
    distributed.shard_batch({"x": np.zeros((6, 2))}, mesh)
  with pytest.raises(ValueError, match="does not divide by its 4 device"):
    distributed.shard_local_batch(np.zeros((6, 2)), mesh)
  with pytest.raises(ValueError, match=r"scalar .* \['y'\] has shape \(\)"):
    distributed.shard_batch({"x": np.zeros((8,)), "y": np.float32(1.0)}, mesh)
  with pytest.raises(ValueError, match="e.g. 4 or 8"):
    distributed.check_batch_size(6, mesh)


def test_initialize_distributed_single_process_and_bad_arguments():
  # One process (no arguments, no launcher variables, or one process named): a no-op.
  assert distributed.initialize_distributed(environ={}) is False
  assert distributed.initialize_distributed(environ={"JAX_NUM_PROCESSES": "1"}) is False
  assert distributed.initialize_distributed(environ={"SLURM_NTASKS": "1"}) is False
  with pytest.raises(ValueError, match="missing: coordinator_address, process_id"):
    distributed.initialize_distributed(num_processes=2, environ={})
  with pytest.raises(ValueError, match="missing: process_id"):
    distributed.initialize_distributed(
      environ={"JAX_COORDINATOR_ADDRESS": "127.0.0.1:1", "JAX_NUM_PROCESSES": "2"}
    )
  with pytest.raises(ValueError, match=r"process_id must be in \[0, num_processes=2\), got 2"):
    distributed.initialize_distributed("127.0.0.1:1", 2, 2, environ={})
  with pytest.raises(ValueError, match="num_processes must be an int >= 1"):
    distributed.initialize_distributed("127.0.0.1:1", 0, 0, environ={})
  with pytest.raises(ValueError, match="JAX_PROCESS_ID='x' must be an int"):
    distributed.initialize_distributed(environ={"JAX_PROCESS_ID": "x"})
  # Complete arguments, but this process's backend is already up: refused before JAX is called.
  jax.devices()
  with pytest.raises(RuntimeError, match="must run before any JAX computation"):
    distributed.initialize_distributed("127.0.0.1:1", 2, 0, environ={})


# ----------------------------------------------------------------------------------------------
# Rollouts.


@pytest.fixture(scope="module")
def rollouts_1_and_4(mesh):
  if jax.device_count() != NUM_DEVICES:
    pytest.skip("needs 4 devices")
  fn = _rollout_fn()
  params = fn.policy.init(jax.random.PRNGKey(0))
  key = jax.random.PRNGKey(7)
  single = fn(params, key, B)
  traces_single = fn.trace_count
  sharded = distributed.sharded_rollout(fn, params, key, B, mesh)
  traces_sharded = fn.trace_count
  again = distributed.sharded_rollout(fn, params, jax.random.PRNGKey(8), B, mesh)
  return dict(
    fn=fn,
    params=params,
    single=single,
    sharded=sharded,
    again=again,
    traces=(traces_single, traces_sharded, fn.trace_count),
  )


@needs_4
def test_sharded_rollout_equals_single_device(rollouts_1_and_4):
  r = rollouts_1_and_4
  single, sharded = r["single"], r["sharded"]
  assert single.actions.sharding.num_devices == 1
  _assert_trees_close(sharded, single)
  # The episodes differ from each other (the comparison is not vacuous).
  assert np.ptp(np.asarray(single.actions[:, 0]), axis=0).min() > 1e-3
  assert len({tuple(x) for x in np.asarray(single.instruction[:, 0])}) > 1
  assert not np.allclose(r["again"].actions, sharded.actions)


@needs_4
def test_sharded_rollout_splits_the_batch_and_does_not_retrace(rollouts_1_and_4, mesh):
  r = rollouts_1_and_4
  sharded = r["sharded"]
  split = distributed.batch_shardings(sharded, mesh)
  assert all(split.values()), split
  # Each device computed its own 2 of the 8 episodes.
  shards = sorted(sharded.chunks.addressable_shards, key=lambda s: s.device.id)
  assert [s.data.shape for s in shards] == [(2, 4, SPEC.L, A)] * 4
  np.testing.assert_allclose(shards[3].data, r["single"].chunks[6:8], rtol=1e-5, atol=1e-6)
  # One trace on one device; the sharded inputs trace once more; a second sharded call
  # (another key, same shapes and shardings) reuses it.
  single_traces, sharded_traces, final_traces = r["traces"]
  assert (single_traces, sharded_traces, final_traces) == (1, 2, 2)


@needs_4
def test_sharded_rollout_program_has_no_all_gather(rollouts_1_and_4, mesh):
  # XLA partitioned the vmapped batch: no collective gathers the env state or the chunks.
  fn, params = rollouts_1_and_4["fn"], rollouts_1_and_4["params"]
  key_rest, reset_keys = distributed.sharded_reset_keys(jax.random.PRNGKey(7), B, mesh)
  hlo = fn.lower(distributed.replicate(params, mesh), reset_keys, key_rest).compile().as_text()
  entry = re.search(r"ENTRY .*", hlo).group(0)
  assert "u32[2,2]" in entry  # per-device reset keys: 8 / 4 rows
  for op in ("all-gather", "all-to-all", "collective-permute"):
    assert not re.search(rf"\b{op}(-start)?\(", hlo), op


@needs_4
def test_sharded_rollout_with_explicit_reset_keys(rollouts_1_and_4, mesh):
  r = rollouts_1_and_4
  key_reset, key_rest = jax.random.split(jax.random.PRNGKey(7))
  reset_keys = jax.random.split(key_reset, B)
  traj = distributed.sharded_rollout(
    r["fn"], r["params"], key_rest, mesh=mesh, reset_keys=reset_keys
  )
  _assert_trees_close(traj, r["single"])
  assert r["fn"].trace_count == 2


@needs_4
def test_sharded_rollout_rejects_bad_batches(rollouts_1_and_4, mesh):
  fn, params = rollouts_1_and_4["fn"], rollouts_1_and_4["params"]
  with pytest.raises(ValueError, match="num_envs size 6 does not divide by the device count 4"):
    distributed.sharded_rollout(fn, params, jax.random.PRNGKey(0), 6, mesh)
  with pytest.raises(ValueError, match="batch size 6 does not divide"):
    distributed.sharded_rollout(
      fn,
      params,
      jax.random.PRNGKey(0),
      mesh=mesh,
      reset_keys=jax.random.split(jax.random.PRNGKey(0), 6),
    )
  with pytest.raises(ValueError, match="num_envs=4 disagrees with reset_keys of shape"):
    distributed.sharded_rollout(
      fn,
      params,
      jax.random.PRNGKey(0),
      4,
      mesh,
      reset_keys=jax.random.split(jax.random.PRNGKey(0), 8),
    )
  with pytest.raises(ValueError, match="needs num_envs or reset_keys"):
    distributed.sharded_rollout(fn, params, jax.random.PRNGKey(0), mesh=mesh)


# ----------------------------------------------------------------------------------------------
# BC and AWAC updates.

N_DEMO, T_DEMO, OBS_DEMO = 6, 12, 4


def _toy_demos():
  rng = np.random.default_rng(0)
  z = rng.normal(size=(N_DEMO, 1, OBS_DEMO - 1)).astype(np.float32)
  t = np.arange(T_DEMO, dtype=np.float32)[None, :, None]
  obs = np.concatenate(
    [
      np.broadcast_to(z, (N_DEMO, T_DEMO, OBS_DEMO - 1)),
      np.broadcast_to(t / T_DEMO, (N_DEMO, T_DEMO, 1)),
    ],
    -1,
  )
  actions = np.sin(z[..., :A] + 0.3 * t).astype(np.float32)
  length = np.array([12, 12, 10, 9, 12, 7], np.int32)
  valid = (np.arange(T_DEMO)[None] < length[:, None])[..., None]
  final = np.concatenate([z[:, 0], (length / T_DEMO)[:, None]], -1).astype(np.float32)
  return data.make_demo_set(
    (obs * valid).astype(np.float32),
    (actions * valid).astype(np.float32),
    rng.integers(1, VOCAB, size=(N_DEMO, W)).astype(np.int32),
    length,
    np.array([1, 0, 1, 1, 0, 1], bool),
    final_obs=final,
    env_name="toy",
  )


def _demo_policy():
  return networks.make_policy(
    networks.NetworkConfig(L=SPEC.L, p=2, hidden_sizes=(16,)), OBS_DEMO, A, VOCAB
  )


@pytest.fixture(scope="module")
def bc_runs(mesh):
  if jax.device_count() != NUM_DEVICES:
    pytest.skip("needs 4 devices")
  policy = _demo_policy()
  config = bc.BCConfig(batch_size=8, updates_per_call=3, learning_rate=3e-3)
  demos = _toy_demos().as_jax()
  out = {}
  for name, m in (("single", None), ("sharded", mesh)):
    update = bc.make_bc_update(policy, SPEC, config, mesh=m)
    state = bc.init_bc_state(policy, jax.random.PRNGKey(0), config)
    demos_m = demos if m is None else distributed.replicate(demos, m)
    if m is not None:
      state = distributed.replicate(state, m)
    history = []
    for i in range(2):
      state, metrics = update(state, demos_m, jax.random.PRNGKey(10 + i))
      history.append(metrics)
    out[name] = dict(state=state, metrics=history, update=update)
  lowered = out["sharded"]["update"].lower(
    out["sharded"]["state"], distributed.replicate(demos, mesh), jax.random.PRNGKey(0)
  )
  out["lowered"] = lowered.as_text()
  out["compiled"] = lowered.compile().as_text()  # the same program: a compilation cache hit
  return out


@needs_4
def test_bc_updates_on_4_devices_equal_1_device(bc_runs):
  single, sharded = bc_runs["single"], bc_runs["sharded"]
  assert int(sharded["state"].step) == 6
  _assert_trees_close(sharded["metrics"], single["metrics"], rtol=1e-4, atol=1e-5)
  _assert_trees_close(sharded["state"], single["state"], rtol=1e-4, atol=1e-5)
  # The updates moved the parameters (the comparison is not vacuous).
  init = bc.init_bc_state(_demo_policy(), jax.random.PRNGKey(0), bc.BCConfig())
  moved = jax.tree_util.tree_map(
    lambda a, b: float(jnp.max(jnp.abs(a - b))), single["state"].params, init.params
  )
  assert max(jax.tree_util.tree_leaves(moved)) > 1e-3


@needs_4
def test_bc_update_keeps_state_replicated_and_pins_the_batch(bc_runs, mesh):
  state = bc_runs["sharded"]["state"]
  for leaf in jax.tree_util.tree_leaves(state):
    assert leaf.sharding.is_fully_replicated and leaf.sharding.num_devices == 4
  assert bc_runs["sharded"]["update"]._cache_size() == 1  # pylint: disable=protected-access
  # The sampled batch [8, ...] is pinned along "data": obs [8, 2, obs], history [8, 2, p, A],
  # history mask [8, 2, p], target [8, 2, L, A], target mask [8, 2, L], instruction [8, 2, W]
  # (W = p = 2 here, so the instruction's shape is the history mask's)
  # (episode and t feed no loss and are dropped before lowering); the partitioned program
  # sums the gradients across devices.
  pinned = set(
    re.findall(
      r'sdy.sharding_constraint %\S+ <@mesh, \[\{"data"\}[^>]*\]> : '
      r"tensor<(8x[0-9x]+)[a-z]",
      bc_runs["lowered"],
    )
  )
  assert {"8x2x4x", "8x2x2x2x", "8x2x2x", "8x2x4x2x"} <= pinned, pinned
  assert re.search(r"\ball-reduce(-start)?\(", bc_runs["compiled"])


@needs_4
def test_bc_and_awac_reject_indivisible_batch(mesh):
  policy = _demo_policy()
  with pytest.raises(
    ValueError, match="BCConfig.batch_size size 6 does not divide by the device count 4"
  ):
    bc.make_bc_update(policy, SPEC, bc.BCConfig(batch_size=6), mesh=mesh)
  critics = critics_lib.make_critics(policy.config, OBS_DEMO, A, VOCAB)
  with pytest.raises(ValueError, match="AWACConfig.batch_size size 10 does not divide"):
    awac.make_awac_update(policy, critics, SPEC, awac.AWACConfig(batch_size=10), mesh=mesh)


@needs_4
def test_awac_update_on_4_devices_equals_1_device(mesh):
  policy = _demo_policy()
  critics = critics_lib.make_critics(policy.config, OBS_DEMO, A, VOCAB)
  episodes = replay_lib.episodes_from_demos(_toy_demos())
  replay = replay_lib.add_episodes(replay_lib.init_replay(8, episodes), episodes)
  config = awac.AWACConfig(batch_size=8, updates_per_call=2, critic_lr=3e-3, actor_lr=1e-3)
  results = {}
  for name, m in (("single", None), ("sharded", mesh)):
    state = awac.init_awac_state(
      critics, policy.init(jax.random.PRNGKey(0)), jax.random.PRNGKey(1), config
    )
    args = (episodes, replay)
    if m is not None:
      state, args = distributed.replicate((state, args), m)
    update = awac.make_awac_update(policy, critics, SPEC, config, mesh=m)
    results[name] = update(state, *args, jax.random.PRNGKey(3))
  (state1, metrics1), (state4, metrics4) = results["single"], results["sharded"]
  _assert_trees_close(metrics4, metrics1, rtol=1e-4, atol=1e-5)
  _assert_trees_close(state4, state1, rtol=1e-4, atol=1e-5)
  assert int(state4.step) == 2
  assert all(leaf.sharding.is_fully_replicated for leaf in jax.tree_util.tree_leaves(state4))


# ----------------------------------------------------------------------------------------------
# Two processes x two host devices (jax.distributed on localhost).


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def _worker(process_id: int, port: int, out_path: str) -> None:
  """One process of the 2-process run (started by the test below)."""
  if process_id == 0:
    joined = distributed.initialize_distributed(f"127.0.0.1:{port}", 2, 0)
  else:  # the environment-variable path
    os.environ.update(
      JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}", JAX_NUM_PROCESSES="2", JAX_PROCESS_ID="1"
    )
    joined = distributed.initialize_distributed()
  mesh = distributed.make_mesh()
  # Each process feeds its own rows: process i holds rows 4i .. 4i+3 of the global batch.
  local = np.arange(4, dtype=np.float32) + 4 * jax.process_index()
  global_rows = distributed.to_host(distributed.shard_local_batch(local, mesh))
  fn = _rollout_fn()
  params = fn.policy.init(jax.random.PRNGKey(0))
  traj = distributed.sharded_rollout(fn, params, jax.random.PRNGKey(7), B, mesh)
  host = distributed.to_host(
    {"actions": traj.actions, "success": traj.success, "mean_success": jnp.mean(traj.success)}
  )  # replicated scalar
  if jax.process_index() == 0:
    with open(out_path, "w") as f:
      json.dump(
        {
          "joined": joined,
          "process_count": jax.process_count(),
          "device_count": jax.device_count(),
          "local_devices": jax.local_device_count(),
          "fully_addressable": bool(traj.actions.is_fully_addressable),
          "global_rows": global_rows.tolist(),
          "actions": host["actions"].tolist(),
          "success": host["success"].tolist(),
          "mean_success": float(host["mean_success"]),
        },
        f,
      )


@needs_4
def test_two_processes_match_one_process(rollouts_1_and_4, tmp_path):
  port = _free_port()
  out = tmp_path / "worker0.json"
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  env = dict(
    os.environ,
    JAX_PLATFORMS="cpu",
    PYTHONPATH=root,
    XLA_FLAGS="--xla_force_host_platform_device_count=2",
  )
  for name in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
    env.pop(name, None)
  procs = [
    subprocess.Popen(
      [sys.executable, os.path.abspath(__file__), "--worker", str(i), str(port), str(out)],
      env=env,
      stdout=subprocess.PIPE,
      stderr=subprocess.STDOUT,
      text=True,
    )
    for i in range(2)
  ]
  logs = []
  for proc in procs:
    try:
      logs.append(proc.communicate(timeout=150)[0])
    except subprocess.TimeoutExpired:
      for p in procs:
        p.kill()
      pytest.fail("2-process run timed out:\n" + "\n".join(logs))
  assert all(p.returncode == 0 for p in procs), "\n".join(logs)
  got = json.loads(out.read_text())
  assert got["joined"] and got["process_count"] == 2
  assert (got["device_count"], got["local_devices"]) == (4, 2)
  assert not got["fully_addressable"]  # each process holds half of the episodes
  np.testing.assert_array_equal(got["global_rows"], np.arange(8))
  single = rollouts_1_and_4["single"]
  np.testing.assert_allclose(got["actions"], single.actions, rtol=1e-5, atol=1e-6)
  np.testing.assert_array_equal(got["success"], single.success)
  np.testing.assert_allclose(got["mean_success"], np.mean(single.success), rtol=1e-6)


if __name__ == "__main__" and len(sys.argv) == 5 and sys.argv[1] == "--worker":
  _worker(int(sys.argv[2]), int(sys.argv[3]), sys.argv[4])
