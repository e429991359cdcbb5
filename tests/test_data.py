"""Tests for cfjax.data: DemoSet, HDF5 save/load validation, generate_demos, chunk-pair sampling."""

import dataclasses
import json
import os
import shutil

import cfjax  # noqa: F401  (XLA flags before jax)
import chex
import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from absl.testing import parameterized
from brax.envs.base import Env, State

from cfjax import data
from cfjax.chunking import ChunkSpec

# --------------------------------------------------------------------------------------------
# A hand-made demo set whose values identify (episode, time).
#   N = 3 episodes, T = 10, obs = 4, A = 2, W = 2; lengths 9, 3, 2.
#   actions[i, t] = [100 i + t + 1, 10 (t + 1)]  (never zero inside an episode)
#   obs[i, t]     = [i, t, 1, -1]
# With L = 4, O = 2 (S = 2), p = 3: episode 0 has pair starts t in {2..8} (7 pairs),
# episode 1 has t = 2 (length 3 > S: 1 pair), episode 2 has none (length 2 <= S). 8 pairs.

N, T, OBS, A, W = 3, 10, 4, 2, 2
LENGTHS = (9, 3, 2)
SPEC = ChunkSpec(L=4, O=2)
P = 3


def _action(i, t):
  return np.array([100 * i + t + 1, 10 * (t + 1)], np.float32)


def _hand_demos(with_final=True):
  obs = np.zeros((N, T, OBS), np.float32)
  actions = np.zeros((N, T, A), np.float32)
  for i, n in enumerate(LENGTHS):
    for t in range(n):
      obs[i, t] = [i, t, 1, -1]
      actions[i, t] = _action(i, t)
  final = np.array([[i, n, 2, -2] for i, n in enumerate(LENGTHS)], np.float32)
  return data.make_demo_set(
    obs,
    actions,
    instruction=[[3, 1], [4, 1], [5, 9]],
    length=LENGTHS,
    success=[True, False, True],
    final_obs=final if with_final else None,
    env_name="toy",
    control_hz=10.0,
    attrs={"seed": [0, 42], "note": "hand"},
  )


@pytest.fixture(scope="module")
def hand_demos():
  return _hand_demos()


def _ref_window(i, s):
  """Reference window at start s of episode i, straight from the definitions."""
  n = LENGTHS[i]
  hist = np.stack(
    [_action(i, s - P + j) if s - P + j >= 0 else np.zeros(A, np.float32) for j in range(P)]
  )
  hist_mask = np.array([1.0 if s - P + j >= 0 else 0.0 for j in range(P)], np.float32)
  tgt = np.stack(
    [_action(i, s + j) if s + j < n else np.zeros(A, np.float32) for j in range(SPEC.L)]
  )
  tgt_mask = np.array([1.0 if s + j < n else 0.0 for j in range(SPEC.L)], np.float32)
  return np.array([i, s, 1, -1], np.float32), hist, hist_mask, tgt, tgt_mask


def _assert_matches_reference(batch, episodes, times):
  for b, (i, t) in enumerate(zip(episodes, times)):
    for w, s in enumerate((t - SPEC.S, t)):
      o, h, hm, g, gm = _ref_window(int(i), int(s))
      np.testing.assert_array_equal(batch.obs[b, w], o)
      np.testing.assert_array_equal(batch.history[b, w], h)
      np.testing.assert_array_equal(batch.history_mask[b, w], hm)
      np.testing.assert_array_equal(batch.target[b, w], g)
      np.testing.assert_array_equal(batch.target_mask[b, w], gm)
    # Both window starts are valid steps, where the episode's one instruction is in force.
    want = [[3, 1], [4, 1], [5, 9]][int(i)]
    np.testing.assert_array_equal(batch.instruction[b], [want, want])


# --------------------------------------------------------------------------------------------
# Chunk-pair sampler.


class SlicerTest(chex.TestCase):
  @chex.variants(with_jit=True, without_jit=True)
  def test_hand_windows(self):
    demos = _hand_demos().as_jax()
    slicer = self.variant(
      jax.vmap(lambda d, e, t: data.slice_chunk_pair(d, e, t, SPEC, P), (None, 0, 0))
    )
    episodes = jnp.array([0, 0, 1], jnp.int32)
    times = jnp.array([2, 8, 2], jnp.int32)
    b = slicer(demos, episodes, times)
    chex.assert_shape(b.obs, (3, 2, OBS))
    chex.assert_shape(b.history, (3, 2, P, A))
    chex.assert_shape(b.history_mask, (3, 2, P))
    chex.assert_shape(b.target, (3, 2, SPEC.L, A))
    chex.assert_shape(b.target_mask, (3, 2, SPEC.L))
    chex.assert_shape(b.instruction, (3, 2, W))
    # Pair (episode 0, t = 2): windows start at 0 and 2.
    #   window 0: history times -3, -2, -1 -> all padding; target times 0..3 -> [1, 10]..[4, 40].
    np.testing.assert_array_equal(b.obs[0, 0], [0, 0, 1, -1])
    np.testing.assert_array_equal(b.history[0, 0], np.zeros((3, 2)))
    np.testing.assert_array_equal(b.history_mask[0, 0], [0, 0, 0])
    np.testing.assert_array_equal(b.target[0, 0], [[1, 10], [2, 20], [3, 30], [4, 40]])
    np.testing.assert_array_equal(b.target_mask[0, 0], [1, 1, 1, 1])
    #   window 1: history times -1, 0, 1 -> [0, a_0, a_1]; target times 2..5.
    np.testing.assert_array_equal(b.obs[0, 1], [0, 2, 1, -1])
    np.testing.assert_array_equal(b.history[0, 1], [[0, 0], [1, 10], [2, 20]])
    np.testing.assert_array_equal(b.history_mask[0, 1], [0, 1, 1])
    np.testing.assert_array_equal(b.target[0, 1], [[3, 30], [4, 40], [5, 50], [6, 60]])
    # Pair (episode 0, t = 8), length 9: window 0 starts at 6, targets 6..9 -> 9 is past the end;
    # window 1 starts at 8, targets 8..11 -> only 8 is valid (10, 11 are even past T = 10).
    np.testing.assert_array_equal(b.history[1, 0], [[4, 40], [5, 50], [6, 60]])
    np.testing.assert_array_equal(b.target[1, 0], [[7, 70], [8, 80], [9, 90], [0, 0]])
    np.testing.assert_array_equal(b.target_mask[1, 0], [1, 1, 1, 0])
    np.testing.assert_array_equal(b.history[1, 1], [[6, 60], [7, 70], [8, 80]])
    np.testing.assert_array_equal(b.history_mask[1, 1], [1, 1, 1])
    np.testing.assert_array_equal(b.target[1, 1], [[9, 90], [0, 0], [0, 0], [0, 0]])
    np.testing.assert_array_equal(b.target_mask[1, 1], [1, 0, 0, 0])
    # Pair (episode 1, t = 2), length 3: actions are [101 + t, 10 (t + 1)].
    np.testing.assert_array_equal(b.target[2, 0], [[101, 10], [102, 20], [103, 30], [0, 0]])
    np.testing.assert_array_equal(b.target_mask[2, 0], [1, 1, 1, 0])
    np.testing.assert_array_equal(b.history[2, 1], [[0, 0], [101, 10], [102, 20]])
    np.testing.assert_array_equal(b.target_mask[2, 1], [1, 0, 0, 0])
    np.testing.assert_array_equal(b.instruction, [[[3, 1]] * 2, [[3, 1]] * 2, [[4, 1]] * 2])
    _assert_matches_reference(b, [0, 0, 1], [2, 8, 2])


class SamplerTest(chex.TestCase):
  # Eager op-by-op dispatch is covered by the slicer test; the sampler is used jitted.
  @chex.variants(with_jit=True)
  def test_samples_valid_pairs_uniformly(self):
    demos = _hand_demos().as_jax()
    sample = self.variant(lambda k, d: data.sample_chunk_pairs(k, d, SPEC, P, 2000))
    b = jax.device_get(sample(jax.random.key(3), demos))
    chex.assert_shape(b.target, (2000, 2, SPEC.L, A))
    ep, t = np.asarray(b.episode), np.asarray(b.t)
    # Only episodes 0 and 1 have pairs; S <= t < length.
    assert set(ep.tolist()) <= {0, 1}
    assert np.all(t >= SPEC.S) and np.all(t < np.asarray(LENGTHS)[ep])
    # 8 valid pairs, each with probability 1/8: expected 250 draws, sd = sqrt(2000/8*7/8) ~ 14.8.
    counts = {(int(e), int(s)): 0 for e, s in [(0, s) for s in range(2, 9)] + [(1, 2)]}
    for e, s in zip(ep, t):
      counts[(int(e), int(s))] += 1
    assert len(counts) == 8
    for pair, c in counts.items():
      assert abs(c - 250) < 6 * 14.8, (pair, c)
    _assert_matches_reference(jax.tree.map(lambda x: x[:64], b), ep[:64], t[:64])

  def test_jit_and_factory_agree(self):
    demos = _hand_demos()
    key = jax.random.key(7)
    jitted = jax.jit(data.sample_chunk_pairs, static_argnums=(2, 3, 4))(
      key, demos.as_jax(), SPEC, P, 16
    )
    sampler = data.make_chunk_pair_sampler(demos, SPEC, P, 16)  # numpy demos in
    factory = sampler(key)
    chex.assert_trees_all_equal(jitted, factory)
    _assert_matches_reference(factory, factory.episode, factory.t)
    assert not np.array_equal(sampler(jax.random.key(8)).t, factory.t)

  def test_no_history(self):
    b = data.make_chunk_pair_sampler(_hand_demos(), SPEC, 0, 4)(jax.random.key(0))
    chex.assert_shape(b.history, (4, 2, 0, A))
    chex.assert_shape(b.history_mask, (4, 2, 0))

  def test_no_valid_episode_raises(self):
    demos = data.select_episodes(_hand_demos(), [2])  # length 2 <= S = 2
    with pytest.raises(ValueError, match=r"every length <= S=2"):
      data.sample_chunk_pairs(jax.random.key(0), demos, SPEC, P, 4)
    with pytest.raises(ValueError, match=r"every length <= S=2"):
      data.make_chunk_pair_sampler(demos, SPEC, P, 4)
    # Traced (nothing concrete to check): masks are all zero and indices are -1.
    b = jax.jit(data.sample_chunk_pairs, static_argnums=(2, 3, 4))(
      jax.random.key(0), demos.as_jax(), SPEC, P, 4
    )
    np.testing.assert_array_equal(b.target_mask, 0)
    np.testing.assert_array_equal(b.history_mask, 0)
    np.testing.assert_array_equal(b.episode, -1)
    np.testing.assert_array_equal(b.t, -1)

  @parameterized.parameters(
    dict(spec=(4, 2), p=-1, batch_size=4, match=r"p \(history length\).*-1"),
    dict(spec=(4, 2), p=3, batch_size=0, match=r"batch_size must be an int >= 1, got 0"),
    dict(spec=None, p=3, batch_size=4, match=r"spec must be a cfjax.chunking.ChunkSpec"),
  )
  def test_bad_arguments(self, spec, p, batch_size, match):
    spec = ChunkSpec(*spec) if spec is not None else (4, 2)
    with pytest.raises(ValueError, match=match):
      data.sample_chunk_pairs(jax.random.key(0), _hand_demos(), spec, p, batch_size)


# --------------------------------------------------------------------------------------------
# In-memory validation.


def test_make_demo_set_rejects_bad_arrays():
  good = _hand_demos()
  obs = np.array(good.obs)
  obs[1, 5, 0] = 3.0  # episode 1 has length 3: step 5 is padding
  with pytest.raises(ValueError, match=r"obs\[1, 5\] is padding \(length\[1\]=3\) but not zero"):
    data.make_demo_set(obs, good.actions, good.instruction, good.length, good.success)
  with pytest.raises(ValueError, match=r"length\[0\]=11 is outside \[0, T=10\]"):
    data.make_demo_set(good.obs, good.actions, good.instruction, [11, 3, 2], good.success)
  actions = np.array(good.actions)
  actions[0, 1, 1] = np.inf
  with pytest.raises(ValueError, match=r"actions\[0, 1\] is not finite"):
    data.make_demo_set(good.obs, actions, good.instruction, good.length, good.success)
  with pytest.raises(ValueError, match=r"actions shape \(3, 9, 2\) disagrees"):
    data.make_demo_set(good.obs, good.actions[:, :9], good.instruction, good.length, good.success)
  with pytest.raises(ValueError, match=r"attrs must be JSON-serialisable"):
    data.make_demo_set(
      good.obs, good.actions, good.instruction, good.length, good.success, attrs={"f": object()}
    )
  # save_demos validates too, so no unloadable file is ever written.
  bad = good.replace(actions=actions)
  with pytest.raises(ValueError, match=r"not finite"):
    data.save_demos("/nonexistent-folder/never.h5", bad)


def test_select_episodes(hand_demos):
  sub = data.select_episodes(hand_demos, np.array([False, True, True]))
  np.testing.assert_array_equal(sub.length, [3, 2])
  np.testing.assert_array_equal(sub.actions, hand_demos.actions[1:])
  assert sub.env_name == "toy" and sub.attrs == hand_demos.attrs


# --------------------------------------------------------------------------------------------
# On disk.


@pytest.fixture(scope="module")
def good_file(tmp_path_factory):
  path = tmp_path_factory.mktemp("demos") / "good.h5"
  data.save_demos(path, _hand_demos())
  return path


def test_a_full_disk_while_saving_demos_is_an_oserror_and_leaves_nothing(tmp_path, monkeypatch):
  # The file is built in memory and written by one Python write: a full disk is an OSError of
  # that write (h5py writing to a full tmpfs itself crashed the process), the temporary file
  # is removed and an existing file is untouched.
  import errno  # pylint: disable=import-outside-toplevel

  from cfjax.data import hdf5  # pylint: disable=import-outside-toplevel

  path = tmp_path / "d.h5"
  path.write_bytes(b"the old file")

  class FullDisk:
    def __init__(self, name, mode):
      self.name = name

    def __enter__(self):
      return self

    def __exit__(self, *exc):
      return False

    def write(self, data):
      raise OSError(errno.ENOSPC, "No space left on device", self.name)

  monkeypatch.setattr(hdf5, "open", FullDisk, raising=False)
  with pytest.raises(OSError) as info:
    data.save_demos(path, _hand_demos())
  assert info.value.errno == errno.ENOSPC
  assert sorted(os.listdir(tmp_path)) == ["d.h5"] and path.read_bytes() == b"the old file"
  monkeypatch.undo()
  data.save_demos(path, _hand_demos())  # the in-memory file is the same file on disk
  chex.assert_trees_all_equal(data.load_demos(path), _hand_demos())


def test_round_trip(hand_demos, good_file):
  loaded = data.load_demos(good_file, env_name="toy", obs_size=OBS, action_size=A)
  chex.assert_trees_all_equal(loaded, hand_demos)  # arrays and static metadata alike
  assert loaded.attrs == {"seed": [0, 42], "note": "hand"}
  assert loaded.length.dtype == np.int32 and loaded.success.dtype == np.bool_
  assert loaded.instruction.dtype == np.int32 and loaded.obs.dtype == np.float32
  # The robomimic-style layout: valid steps only, per-episode attrs, /data attrs.
  with h5py.File(good_file, "r") as f:
    d = f["data"]
    assert d.attrs["cfjax_format_version"] == 2
    assert d.attrs["total"] == 9 + 3 + 2
    assert d.attrs["num_demos"] == 3
    assert json.loads(d.attrs["env_args"])["env_name"] == "toy"
    assert d["demo_1"].attrs["num_samples"] == 3 and not d["demo_1"].attrs["success"]
    assert d["demo_1/obs"].shape == (3, OBS) and d["demo_1/actions"].shape == (3, A)
    np.testing.assert_array_equal(d["demo_1/instruction"][()], [[4, 1]] * 3)  # per step


def test_round_trip_without_final_obs(tmp_path):
  demos = _hand_demos(with_final=False)
  data.save_demos(tmp_path / "d.h5", demos)
  loaded = data.load_demos(tmp_path / "d.h5")
  assert loaded.final_obs is None
  chex.assert_trees_all_equal(loaded, demos)


def _per_step_demos():
  """Hand demos whose instruction switches mid-episode (as arm_chain's does)."""
  demos = _hand_demos()
  ins = np.array(demos.instruction)
  ins[0, 5:9] = [6, 2]  # episode 0 (length 9): a new instruction from step 5 on
  return dataclasses.replace(demos, instruction=ins)


def test_per_step_instructions_round_trip_and_reach_the_windows(tmp_path):
  demos = _per_step_demos()
  data.check_demos(demos)
  data.save_demos(tmp_path / "d.h5", demos)
  loaded = data.load_demos(tmp_path / "d.h5")
  chex.assert_trees_all_equal(loaded, demos)
  # Pair (episode 0, t = 6): the windows start at 4 (old instruction) and 6 (the new one).
  b = data.slice_chunk_pair(loaded.as_jax(), jnp.int32(0), jnp.int32(6), SPEC, P)
  np.testing.assert_array_equal(b.instruction, [[3, 1], [6, 2]])


def test_version_1_file_reads_with_the_instruction_repeated(tmp_path, good_file):
  """A file of format 1 (one instruction per episode) loads into today's per-step layout."""
  path = tmp_path / "v1.h5"
  shutil.copy(good_file, path)
  with h5py.File(path, "r+") as f:
    f["data"].attrs["cfjax_format_version"] = 1
    for i in range(len(LENGTHS)):
      g = f[f"data/demo_{i}"]
      first = g["instruction"][0]
      del g["instruction"]
      g.create_dataset("instruction", data=first)
      del g.attrs["sha256"]  # version-1 files could predate the digest
  loaded = data.load_demos(path)
  chex.assert_trees_all_equal(loaded, _hand_demos())
  assert loaded.format_version == data.FORMAT_VERSION == 2


def test_padding_instruction_must_be_zero():
  demos = _hand_demos()
  ins = np.array(demos.instruction)
  ins[1, 5] = [4, 1]  # episode 1 has length 3
  with pytest.raises(ValueError, match=r"DemoSet.instruction\[1, 5\] is padding"):
    data.check_demos(dataclasses.replace(demos, instruction=ins))


def test_save_is_atomic(tmp_path, good_file, monkeypatch):
  path = tmp_path / "d.h5"
  shutil.copy(good_file, path)
  before = path.read_bytes()

  def failing_replace(src, dst):
    raise OSError("disk full (simulated)")

  monkeypatch.setattr(os, "replace", failing_replace)
  other = data.select_episodes(_hand_demos(), [0])
  with pytest.raises(OSError, match="simulated"):
    data.save_demos(path, other)
  assert path.read_bytes() == before  # the old file is untouched
  assert os.listdir(tmp_path) == ["d.h5"]  # and no temporary file is left behind
  monkeypatch.undo()
  data.save_demos(path, other)  # overwriting works
  assert data.load_demos(path).num_episodes == 1
  assert os.listdir(tmp_path) == ["d.h5"]


def _edit(path, fn):
  with h5py.File(path, "a") as f:
    fn(f)


def _truncate(path):
  raw = path.read_bytes()
  path.write_bytes(raw[: len(raw) // 2])


def _del(name):
  return lambda p: _edit(p, lambda f: f.__delitem__(name))


def _set_attr(obj, name, value):
  return lambda p: _edit(p, lambda f: f[obj].attrs.__setitem__(name, value))


def _reshape_obs(p):
  def fn(f):
    del f["data/demo_1/obs"]
    f["data/demo_1"].create_dataset("obs", data=np.zeros((3, 5), np.float32))

  _edit(p, fn)


def _nan_obs(p):
  def fn(f):
    f["data/demo_0/obs"][2, 1] = np.nan

  _edit(p, fn)


CORRUPTIONS = {
  "truncated": (_truncate, r"not a readable HDF5 .*truncated, corrupt or not HDF5"),
  "not_hdf5": (lambda p: p.write_text("obs,actions\n1,2\n"), r"good.h5: not a readable HDF5"),
  "deleted_dataset": (_del("data/demo_1/actions"), r"/data/demo_1 has no dataset 'actions'"),
  "deleted_data_group": (_del("data"), r"has no /data group"),
  "wrong_version": (
    _set_attr("data", "cfjax_format_version", 3),
    r"cfjax_format_version=3, this cfjax reads versions 1 and 2",
  ),
  "missing_version": (
    lambda p: _edit(p, lambda f: f["data"].attrs.__delitem__("cfjax_format_version")),
    r"no 'cfjax_format_version' attribute; expected "
    r"cfjax_format_version=2",
  ),
  "shapes_disagree": (_reshape_obs, r"/data/demo_1/obs has shape \(3, 5\), expected \(3, 4\)"),
  "num_samples_disagree": (
    _set_attr("data/demo_1", "num_samples", 2),
    r"/data/demo_1/obs has 3 steps, but /data/demo_1.num_samples=2",
  ),
  "num_samples_too_big": (
    _set_attr("data/demo_1", "num_samples", 12),
    r"num_samples=12 is outside \[0, max_steps=10\]",
  ),
  "total_disagrees": (
    _set_attr("data", "total", 13),
    r"/data.total=13, but the episodes' num_samples sum to 14",
  ),
  "missing_success": (
    lambda p: _edit(p, lambda f: f["data/demo_2"].attrs.__delitem__("success")),
    r"/data/demo_2 has no attribute 'success'",
  ),
  "nan": (_nan_obs, r"/data/demo_0/obs has 1 non-finite value\(s\), first at index \(2, 1\)"),
  "final_obs_some": (
    _del("data/demo_1/final_obs"),
    r"/data/demo_1 lacks final_obs, but the earlier episodes have it",
  ),
  "missing_demo": (_del("data/demo_2"), r"has 2 demo_<i> groups, but num_demos=3"),
  # Finite values that are wrong: a changed entry breaks the episode's digest; without a
  # digest (a file from before it), an absurd magnitude is still refused.
  "edited_value": (
    lambda p: _edit(p, lambda f: f["data/demo_1/actions"].__setitem__((0, 0), 1e30)),
    r"/data/demo_1 does not match its sha256 digest",
  ),
  "small_edit": (
    lambda p: _edit(
      p, lambda f: f["data/demo_0/obs"].__setitem__((1, 1), f["data/demo_0/obs"][1, 1] + 1e-3)
    ),
    r"/data/demo_0 does not match its sha256",
  ),
  "absurd_without_digest": (
    lambda p: _edit(
      p,
      lambda f: (
        f["data/demo_1"].attrs.__delitem__("sha256"),
        f["data/demo_1/actions"].__setitem__((0, 0), 1e30),
      ),
    ),
    r"/data/demo_1/actions holds 1e\+30, beyond the ±10000",
  ),
}


@pytest.mark.parametrize("name", sorted(CORRUPTIONS))
def test_load_rejects_corrupt_file(name, good_file, tmp_path):
  corrupt, match = CORRUPTIONS[name]
  path = tmp_path / "good.h5"
  shutil.copy(good_file, path)
  corrupt(path)
  with pytest.raises(data.DemoFormatError, match=match) as info:
    data.load_demos(path)
  assert str(path) in str(info.value)  # every message names the file
  assert isinstance(info.value, ValueError)


@pytest.mark.parametrize(
  "kwargs, match",
  [
    (dict(env_name="other"), r"env_name='toy', expected env_name='other'"),
    (dict(action_size=3), r"action_size=2, expected action_size=3"),
    (dict(obs_size=7), r"obs_size=4, expected obs_size=7"),
  ],
)
def test_load_rejects_unexpected_env(kwargs, match, good_file):
  with pytest.raises(data.DemoFormatError, match=match):
    data.load_demos(good_file, **kwargs)


def test_load_missing_file(tmp_path):
  path = tmp_path / "absent.h5"
  with pytest.raises(data.DemoFileNotFoundError, match="absent.h5") as info:
    data.load_demos(path)
  assert isinstance(info.value, FileNotFoundError) and isinstance(info.value, ValueError)
  with pytest.raises(data.DemoFormatError, match="is a folder"):
    data.load_demos(tmp_path)


# --------------------------------------------------------------------------------------------
# generate_demos on a toy env (the real arm env lives in envs/).


class PointLineEnv(Env):
  """A point on a line moving towards a random integer goal; brax Env interface.

  obs = [pos, goal, step, cum] where cum is the running sum of action[1]. The expert moves
  +1 per step, so the goal n is reached at step n (done and success there) when n <= horizon;
  otherwise the episode times out at step = horizon without success. action[1] is expert noise
  (uniform [0, 1) from the per-step key) that only feeds ``cum``.
  """

  horizon = 6
  control_hz = 10.0
  instruction_length = 2
  vocab = ("zero", "one", "two")
  name = "point_line"

  def __init__(self):
    self.reset_traces = 0

  def reset(self, rng):
    self.reset_traces += 1  # Python side effect: counts traces, not calls
    goal = jax.random.randint(rng, (), 1, 2 * self.horizon).astype(jnp.float32)  # 1..11
    info = dict(
      instruction=jnp.array([goal.astype(jnp.int32) % 3, 7], jnp.int32),
      success=jnp.zeros(()),
      step=jnp.zeros((), jnp.int32),
    )
    obs = jnp.array([0.0, goal, 0.0, 0.0])
    return State(pipeline_state=None, obs=obs, reward=jnp.zeros(()), done=jnp.zeros(()), info=info)

  def step(self, state, action):
    pos, goal, _, cum = state.obs
    step = state.info["step"] + 1
    pos = pos + action[0]
    success = jnp.maximum(state.info["success"], (pos >= goal).astype(jnp.float32))
    done = jnp.maximum(success, (step >= self.horizon).astype(jnp.float32))
    obs = jnp.array([pos, goal, step.astype(jnp.float32), cum + action[1]])
    info = dict(state.info, success=success, step=step)
    return state.replace(obs=obs, reward=success, done=done, info=info)

  def expert(self, state, key):
    del state
    return jnp.array([1.0, jax.random.uniform(key)])

  @property
  def observation_size(self):
    return 4

  @property
  def action_size(self):
    return 2

  @property
  def backend(self):
    return "toy"


@pytest.fixture(scope="module")
def toy_env():
  return PointLineEnv()


@pytest.fixture(scope="module")
def all_demos(toy_env):
  # 10 episodes in batches of 4: 3 batches, the last one padded with 2 discarded episodes.
  return data.generate_demos(toy_env, jax.random.key(11), 10, batch_size=4, keep="all")


def test_generate_records_episodes(all_demos):
  d, h = all_demos, PointLineEnv.horizon
  assert d.num_episodes == 10 and d.max_steps == h and d.obs_size == 4 and d.action_size == 2
  goal = d.obs[:, 0, 1].astype(int)
  assert np.all((goal >= 1) & (goal <= 11))
  # The expert moves +1 a step: goal n is reached at step n, so length = min(n, H) and
  # success = (n <= H); done at the horizon otherwise.
  np.testing.assert_array_equal(d.length, np.minimum(goal, h))
  np.testing.assert_array_equal(d.success, goal <= h)
  assert 0 < d.success.sum() < 10  # the seed gives both outcomes
  valid = np.arange(h)[None] < d.length[:, None]
  np.testing.assert_array_equal(d.instruction[..., 0], (goal % 3)[:, None] * valid)
  np.testing.assert_array_equal(d.instruction[..., 1], 7 * valid)
  for i in range(10):
    n = d.length[i]
    # obs[t] is the observation before action t: pos = step = t.
    np.testing.assert_array_equal(d.obs[i, :n, 0], np.arange(n))
    np.testing.assert_array_equal(d.obs[i, :n, 2], np.arange(n))
    np.testing.assert_array_equal(d.actions[i, :n, 0], 1.0)
    # cum before step t+1 minus cum before step t is the noise of action t.
    noise = d.actions[i, :n, 1]
    np.testing.assert_allclose(np.diff(d.obs[i, :n, 3]), noise[:-1], rtol=1e-6)
    assert np.all((noise >= 0) & (noise < 1)) and len(set(noise.tolist())) == n
    np.testing.assert_allclose(d.final_obs[i], [n, goal[i], n, noise.sum()], rtol=1e-6)
    np.testing.assert_array_equal(d.obs[i, n:], 0)  # zero padding after the episode
    np.testing.assert_array_equal(d.actions[i, n:], 0)
  attrs = d.attrs
  assert attrs["num_attempted"] == 10 and attrs["num_kept"] == 10
  assert attrs["kept_fraction"] == 1.0
  assert attrs["success_rate"] == pytest.approx(d.success.mean())
  assert d.env_name == "point_line" and d.control_hz == 10.0


def test_generate_keeps_successes_only(toy_env, all_demos, tmp_path):
  kept = data.generate_demos(toy_env, jax.random.key(11), 10, batch_size=4)
  assert np.all(kept.success)
  expected = data.select_episodes(all_demos, all_demos.success)  # same keys, same episodes
  for field in ("obs", "actions", "instruction", "length", "final_obs"):
    np.testing.assert_array_equal(getattr(kept, field), getattr(expected, field))
  n_succ = int(all_demos.success.sum())
  assert kept.attrs["num_kept"] == n_succ
  assert kept.attrs["kept_fraction"] == pytest.approx(n_succ / 10)
  # Generated sets survive a save/load round trip, and give chunk pairs.
  data.save_demos(tmp_path / "gen.h5", kept)
  loaded = data.load_demos(tmp_path / "gen.h5", env_name="point_line", action_size=2)
  chex.assert_trees_all_equal(loaded, kept)
  b = data.make_chunk_pair_sampler(loaded, ChunkSpec(L=3, O=2), 2, 8)(jax.random.key(0))
  assert np.all(b.t < loaded.length[b.episode])


def test_generate_compiles_once_and_ignores_batch_size(all_demos):
  env = PointLineEnv()
  one = data.generate_demos(env, jax.random.key(11), 10, batch_size=10, keep="all")
  assert env.reset_traces == 1
  # Episode i's keys do not depend on the batch size (all_demos used batch_size=4).
  for field in ("obs", "actions", "instruction", "length", "success", "final_obs"):
    np.testing.assert_array_equal(getattr(one, field), getattr(all_demos, field))
  data.generate_demos(env, jax.random.key(12), 3, batch_size=10, keep="all")
  assert env.reset_traces == 1  # same env and batch size: the compiled rollout is reused


def test_host_loop_generates_the_same_demos(all_demos):
  # loop="host" steps the env from Python through its shared jitted batched step.
  host = data.generate_demos(
    PointLineEnv(), jax.random.key(11), 10, batch_size=4, keep="all", loop="host"
  )
  for field in ("obs", "actions", "instruction", "length", "success", "final_obs"):
    np.testing.assert_array_equal(getattr(host, field), getattr(all_demos, field))


@pytest.mark.parametrize(
  "kwargs, match",
  [
    (
      dict(num_episodes=4, batch_size=4, loop="while"),
      r"loop must be one of \('scan', 'host'\), got 'while'",
    ),
    (dict(num_episodes=0, batch_size=4), r"num_episodes must be an int >= 1, got 0"),
    (dict(num_episodes=4, batch_size=0), r"batch_size must be an int >= 1, got 0"),
    (
      dict(num_episodes=4, batch_size=4, keep="best"),
      r"keep must be one of \('success', 'all'\), got 'best'",
    ),
  ],
)
def test_generate_bad_arguments(toy_env, kwargs, match):
  with pytest.raises(ValueError, match=match):
    data.generate_demos(toy_env, jax.random.key(0), **kwargs)
