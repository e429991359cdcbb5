"""Tests of cfjax.metrics (metric definition version 1) against hand-derived values."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from absl.testing import parameterized
from flax import struct

from cfjax import metrics
from cfjax.chunking import ChunkSpec

STATIC = ("spec", "control_hz", "hf_cutoff")
SPEC = ChunkSpec(L=4, O=2)  # S = 2
B, T, A = 2, 12, 3
K = 6  # ceil(12 / 2)


def _chunks_from(signal, spec, num_chunks):
  """Chunks that agree with ``signal [B, T', A]`` at their absolute times: c_k[j] = x[kS + j]."""
  idx = np.arange(num_chunks)[:, None] * spec.S + np.arange(spec.L)[None]  # [K, L]
  return signal[:, idx]  # [B, K, L, A]


def _line(num_steps, slope, offset):
  t = np.arange(num_steps, dtype=np.float32)[:, None]
  return offset + slope * t  # [T', A]


SLOPE = np.array([0.5, -1.0, 2.0], np.float32)
OFFSET = np.array([1.0, 2.0, -3.0], np.float32)


# One compiled function per (shape, static config), shared by the tests below: compilation, not
# the arithmetic, dominates this file's run time on CPU. compute's arguments are checked at trace
# time, so jit exercises the same code path as eager calls (which cost ~10x more here: every
# primitive compiles on its own), and the tiny success/HF functions run under both variants.
COMPUTE = jax.jit(metrics.compute, static_argnames=STATIC)
PER_EPISODE = jax.jit(metrics.compute_per_episode, static_argnames=STATIC)


def _np_hf_ratio(x, hf_cutoff=0.5):
  """Reference: one-sided Parseval-weighted rfft energy ratio of ``x [n, A]`` (float64)."""
  n = x.shape[0]
  xc = x.astype(np.float64) - x.mean(0)
  power = (np.abs(np.fft.rfft(xc, axis=0)) ** 2).sum(-1)
  m = np.arange(power.size)
  weight = np.where(2 * m == n, 1.0, 2.0) * (m >= 1)
  total = (weight * power).sum()
  return (weight * power * (m >= hf_cutoff * n / 2 - 1e-9)).sum() / total if total > 1e-20 else 0.0


def _line_batch():
  line = _line(T + 2, SLOPE, OFFSET)  # chunks reach to t = 13
  return np.stack([line[:T]] * B), _chunks_from(np.stack([line] * B), SPEC, K)


def test_constant_signal_all_zero():
  executed = np.broadcast_to(np.array([0.3, -1.2, 2.0], np.float32), (B, T, A))
  chunks = np.broadcast_to(np.array([0.3, -1.2, 2.0], np.float32), (B, K, 4, A))
  out = COMPUTE(executed, chunks, SPEC)
  for key in metrics.METRIC_KEYS:
    # Every difference and seam discrepancy is 0; Bratio = 0 / |a|; Bratio_step = 0 / EPS;
    # HF ratios: zero energy after mean removal -> 0 by definition.
    np.testing.assert_allclose(out[key], 0.0, atol=1e-7, err_msg=key)
  assert int(out["num_episodes"]) == B


def test_straight_line():
  executed, chunks = _line_batch()
  for out in (COMPUTE(executed, chunks, SPEC), metrics.make_compute(SPEC)(executed, chunks)):
    # Δa = slope every step: msd1 = 0.25 + 1 + 4 = 5.25, tv_l1 = 0.5 + 1 + 2 = 3.5;
    # Δ²a = Δ³a = 0; chunks agree on every overlap -> Bjump = Bratio = Bratio_step = 0;
    # Δa is constant -> HF_ratio_Δ = 0 (zero energy).
    np.testing.assert_allclose(out["msd1"], 5.25, rtol=1e-6)
    np.testing.assert_allclose(out["tv_l1"], 3.5, rtol=1e-6)
    for key in ("msd2", "msd3", "bjump", "bratio", "bratio_step", "hf_ratio_delta"):
      np.testing.assert_allclose(out[key], 0.0, atol=1e-5, err_msg=key)
    # Every step, the seams' included, is the slope: ||(0.5, 1, 2)|| = sqrt(5.25); ratio 1.
    np.testing.assert_allclose(out["seam_step"], np.sqrt(5.25), rtol=1e-6)
    np.testing.assert_allclose(out["seam_step_ratio"], 1.0, rtol=1e-6)


def test_make_compute_is_one_jitted_function_per_static_config():
  # The evaluation calls it per executor: one compilation per geometry, not one per call.
  fn = metrics.make_compute(SPEC, hf_cutoff=0.5)
  assert fn is metrics.make_compute(SPEC, hf_cutoff=0.5, control_hz=10)
  assert fn is not metrics.make_compute(SPEC, per_episode=True)
  with pytest.raises(ValueError, match="hf_cutoff"):
    metrics.make_compute(SPEC, hf_cutoff=1.5)
  with pytest.raises(ValueError, match="control_hz"):
    metrics.make_compute(SPEC, control_hz=0.0)


def test_bjump_constant_offset():
  executed, chunks = _line_batch()
  chunks = chunks.copy()
  v = np.array([0.3, 0.4, 0.0], np.float32)
  # Episode 0: chunk k shifted by k*v, so every overlap entry differs by exactly v:
  # c_k[j] - c_{k-1}[j+S] = k v - (k-1) v = v, ||v|| = 0.5.  Episode 1 unshifted: 0.
  chunks[0] += np.arange(K, dtype=np.float32)[:, None, None] * v
  np.testing.assert_allclose(PER_EPISODE(executed, chunks, SPEC)["bjump"], [0.5, 0.0], atol=1e-5)
  np.testing.assert_allclose(COMPUTE(executed, chunks, SPEC)["bjump"], 0.25, atol=1e-5)


def test_chunk_mask_drops_seams():
  executed, chunks = _line_batch()
  chunks = chunks.copy()
  chunks[:, 3] += np.array([0.0, 0.0, 1.0], np.float32)  # chunk 3 off by 1 in dim 2
  # Seams 3 and 4 each touch chunk 3: 2 seams x 2 positions with ||δ|| = 1 among 5 x 2.
  np.testing.assert_allclose(COMPUTE(executed, chunks, SPEC)["bjump"], 4 / 10, rtol=1e-6)
  chunk_mask = np.ones((B, K), bool)
  chunk_mask[0, 3] = False  # leaves seams 1, 2, 5: all 0
  out = PER_EPISODE(executed, chunks, SPEC, chunk_mask=chunk_mask)
  np.testing.assert_allclose(out["bjump"], [0.0, 0.4], atol=1e-6)


def test_bratio_and_bratio_step_by_hand():
  spec = ChunkSpec(L=3, O=2)  # S = 1, T = 3 -> K = 3
  chunks = np.array(
    [[[0.0], [1.0], [2.0]], [[1.0], [3.0], [5.0]], [[4.0], [8.0], [9.0]]], np.float32
  )[None]
  executed = np.array([[1.0], [-2.0], [3.0]], np.float32)[None]
  out = COMPUTE(executed, chunks, spec)
  # Seam 1: δ = c1[0:2] - c0[1:3] = [1-1, 3-2] = [0, 1]; overlap step |c1[1]-c1[0]| = 2.
  # Seam 2: δ = c2[0:2] - c1[1:3] = [4-3, 8-5] = [1, 3]; overlap step |8-4| = 4.
  # Bjump = (0 + 1 + 1 + 3) / 4 = 1.25; mean |a| = (1 + 2 + 3) / 3 = 2 -> Bratio = 0.625.
  # Bratio_step = mean(0.5 / 2, 2 / 4) = (0.25 + 0.5) / 2 = 0.375.
  np.testing.assert_allclose(out["bjump"], 1.25, rtol=1e-6)
  np.testing.assert_allclose(out["bratio"], 0.625, rtol=1e-6)
  np.testing.assert_allclose(out["bratio_step"], 0.375, rtol=1e-6)
  # Δa = [-3, 5]: msd1 = (9 + 25) / 2 = 17, tv = 4; Δ²a = [8]: msd2 = 64; no Δ³a -> NaN.
  # Δa has n = 2 samples: its one non-DC bin (Nyquist, 5 Hz) is high -> HF_ratio_Δ = 1.
  np.testing.assert_allclose(out["msd1"], 17.0, rtol=1e-6)
  np.testing.assert_allclose(out["tv_l1"], 4.0, rtol=1e-6)
  np.testing.assert_allclose(out["msd2"], 64.0, rtol=1e-6)
  np.testing.assert_allclose(out["hf_ratio_delta"], 1.0, rtol=1e-6)
  assert np.isnan(out["msd3"])


def test_seam_step_by_hand_with_no_overlap():
  # O = 0, L = S = 2: seams at t = 2, 4. ã = [0, 0, 1, 1, 3, 3]: seam steps |1-0| = 1 and
  # |3-1| = 2 -> 1.5; all steps (0, 1, 0, 2, 0) -> mean 0.6 -> ratio 2.5. With the last step
  # masked, both seams stay valid and the mean step is (0 + 1 + 0 + 2) / 4 = 0.75 -> ratio 2.
  spec = ChunkSpec(L=2, O=0)
  executed = np.array([0.0, 0.0, 1.0, 1.0, 3.0, 3.0], np.float32)[None, :, None]
  chunks = executed.reshape(1, 3, 2, 1)
  out = COMPUTE(executed, chunks, spec)
  np.testing.assert_allclose(out["seam_step"], 1.5, rtol=1e-6)
  np.testing.assert_allclose(out["seam_step_ratio"], 2.5, rtol=1e-6)
  masked = COMPUTE(executed, chunks, spec, mask=np.arange(6)[None] < 5)
  np.testing.assert_allclose(masked["seam_step"], 1.5, rtol=1e-6)
  np.testing.assert_allclose(masked["seam_step_ratio"], 2.0, rtol=1e-6)
  # A mask ending before the second seam leaves only the first one.
  short = COMPUTE(executed, chunks, spec, mask=np.arange(6)[None] < 4)
  np.testing.assert_allclose(short["seam_step"], 1.0, rtol=1e-6)


def test_no_overlap_seam_metrics_undefined():
  spec = ChunkSpec(L=2, O=0)
  out = COMPUTE(np.zeros((1, 4, 1), np.float32), np.zeros((1, 2, 2, 1), np.float32), spec)
  for key in ("bjump", "bratio", "bratio_step"):
    assert np.isnan(out[key]), key
  assert out["msd1"] == 0.0


LENGTHS = (12, 7, 0)


@pytest.fixture(scope="module")
def masked_batch():
  rng = np.random.default_rng(0)
  executed = rng.normal(size=(3, T, A)).astype(np.float32)
  chunks = rng.normal(size=(3, K, 4, A)).astype(np.float32)
  mask = np.arange(T)[None] < np.array(LENGTHS)[:, None]
  garbage = executed.copy()
  garbage[~mask] = 1e3  # the padded tail must not matter
  per = PER_EPISODE(garbage, chunks, SPEC, mask=mask)
  return executed, chunks, mask, garbage, per


def test_masked_equals_valid_prefix(masked_batch):
  executed, chunks, mask, garbage, per = masked_batch
  for i, n in enumerate(LENGTHS[:2]):
    xp, cp = executed[i, :n], chunks[i, : -(-n // SPEC.S)]
    # Unmasked metrics of the prefix alone (tiled to B = 2 to reuse a compiled shape).
    ref = PER_EPISODE(np.stack([xp, xp]), np.stack([cp, cp]), SPEC)
    for key in metrics.METRIC_KEYS:
      np.testing.assert_allclose(
        per[key][i], ref[key][0], rtol=1e-4, atol=1e-5, err_msg=f"{key} episode {i}"
      )
    # Masked HF ratios are the exact DFT ratios of the prefix (and of its differences).
    np.testing.assert_allclose(per["hf_ratio"][i], _np_hf_ratio(xp), rtol=1e-4)
    np.testing.assert_allclose(
      per["hf_ratio_delta"][i], _np_hf_ratio(np.diff(xp, axis=0)), rtol=1e-4
    )
  # The empty episode is undefined everywhere and left out of the batch average.
  assert all(np.isnan(per[key][2]) for key in metrics.METRIC_KEYS)
  np.testing.assert_array_equal(per["num_valid_steps"], LENGTHS)
  out = COMPUTE(garbage, chunks, SPEC, mask=mask)
  for key in metrics.METRIC_KEYS:
    np.testing.assert_allclose(out[key], np.nanmean(np.asarray(per[key])), rtol=1e-5, err_msg=key)
  assert int(out["num_episodes"]) == 2


def test_vmapped_episode_metrics_match_batch(masked_batch):
  _, chunks, mask, garbage, per = masked_batch
  vm = jax.jit(jax.vmap(lambda x, c, m: metrics.episode_metrics(x, c, SPEC, mask=m)))(
    garbage, chunks, mask
  )
  for key in metrics.METRIC_KEYS:
    np.testing.assert_allclose(vm[key], per[key], rtol=1e-5, err_msg=key)


@struct.dataclass
class _Trajectory:
  """The fields of cfjax.rollouts.Trajectory that compute_trajectory reads."""

  actions: jax.Array
  chunks: jax.Array
  valid: jax.Array
  chunk_valid: jax.Array
  query_period: int = struct.field(pytree_node=False, default=1)


def test_compute_trajectory(masked_batch):
  _, chunks, mask, garbage, per = masked_batch
  traj = _Trajectory(
    actions=garbage,
    chunks=chunks,
    valid=mask.astype(np.float32),
    chunk_valid=mask[:, :: SPEC.S].astype(np.float32),
    query_period=2,
  )
  got = jax.jit(lambda tr: metrics.compute_trajectory(tr, SPEC, per_episode=True))(traj)
  for key in metrics.METRIC_KEYS:
    np.testing.assert_allclose(got[key], per[key], rtol=1e-6, err_msg=key)
  # An executor that queries every step (temporal ensembling): chunks overlap on L - 1 steps.
  assert metrics.metric_spec(SPEC, 1) == ChunkSpec(L=4, O=3)
  traj = traj.replace(query_period=1)
  with pytest.raises(ValueError, match=r"K = ceil\(T/S\) = 12"):
    metrics.compute_trajectory(traj, SPEC)


class ShapeErrorTest(parameterized.TestCase):
  @parameterized.named_parameters(
    ("executed_rank", (B, T), (B, K, 4, A), None, None, "executed must be"),
    ("batch", (B, T, A), (B + 1, K, 4, A), None, None, "disagree on B or A"),
    ("action", (B, T, A), (B, K, 4, A + 1), None, None, r"\(2, 6, 4, 4\)"),
    ("length_vs_spec", (B, T, A), (B, K, 5, A), None, None, "spec has L=4"),
    ("chunks_vs_time", (B, T, A), (B, K + 1, 4, A), None, None, r"K = ceil\(T/S\) = 6"),
    ("mask", (B, T, A), (B, K, 4, A), (B, T + 1), None, r"mask must be \[B, T\] = \(2, 12\)"),
    (
      "chunk_mask",
      (B, T, A),
      (B, K, 4, A),
      None,
      (B, K - 1),
      r"chunk_mask must be \[B, K\] = \(2, 6\)",
    ),
  )
  def test_mismatched_shapes(self, ex_shape, ch_shape, mask_shape, cmask_shape, match):
    mask = None if mask_shape is None else np.ones(mask_shape, bool)
    cmask = None if cmask_shape is None else np.ones(cmask_shape, bool)
    with pytest.raises(ValueError, match=match):
      metrics.compute(
        np.zeros(ex_shape, np.float32),
        np.zeros(ch_shape, np.float32),
        SPEC,
        mask=mask,
        chunk_mask=cmask,
      )

  def test_bad_parameters(self):
    x, c = np.zeros((B, T, A), np.float32), np.zeros((B, K, 4, A), np.float32)
    with pytest.raises(ValueError, match="hf_cutoff"):
      metrics.compute(x, c, SPEC, hf_cutoff=1.5)
    with pytest.raises(ValueError, match="control_hz"):
      metrics.compute(x, c, SPEC, control_hz=0.0)
    with pytest.raises(ValueError, match="ChunkSpec"):
      metrics.compute(x, c, (4, 2))
    holes = np.ones((B, T), bool)
    holes[1, 3] = False
    with pytest.raises(ValueError, match=r"rows \[1\]"):
      metrics.compute(x, c, SPEC, mask=holes)


class HFRatioTest(chex.TestCase):
  @chex.variants(with_jit=True, without_jit=True)
  def test_two_tones(self):
    # T = 40 at 10 Hz: bin m is 0.25 m Hz; Nyquist 5 Hz. Dim 0: a1 = 1 at bin 3 (0.75 Hz),
    # b1 = 0.5 at bin 14 (3.5 Hz); dim 1: a2 = 0.5 at bin 5 (1.25 Hz), b2 = 2 at bin 18 (4.5 Hz).
    # A tone of amplitude c on an interior bin has energy ∝ c²/2 whichever phase.
    # cutoff 0.5 -> f_c = 2.5 Hz (bin 10): ratio = (0.25 + 4) / (1 + 0.25 + 0.25 + 4) = 4.25/5.5.
    # cutoff 0.2 -> f_c = 1 Hz (bin 4): bin 5 is high too: (0.25 + 0.25 + 4) / 5.5 = 4.5 / 5.5.
    t = np.arange(40)
    w = 2 * np.pi * t / 40
    x = np.stack(
      [
        1.0 * np.cos(3 * w) + 0.5 * np.sin(14 * w) + 7.0,
        0.5 * np.sin(5 * w + 0.3) + 2.0 * np.cos(18 * w) - 1.0,
      ],
      -1,
    ).astype(np.float32)
    fn = self.variant(metrics.hf_ratio, static_argnames=("hf_cutoff",))
    np.testing.assert_allclose(fn(x), 4.25 / 5.5, rtol=1e-5)
    np.testing.assert_allclose(fn(x, hf_cutoff=0.2), 4.5 / 5.5, rtol=1e-5)
    # Single dim: b1² / (a1² + b1²) = 0.25 / 1.25 = 0.2.
    np.testing.assert_allclose(fn(x[:, :1]), 0.2, rtol=1e-5)

  @chex.variants(with_jit=True, without_jit=True)
  def test_nyquist_bin_counts_once(self):
    # x = cos(2π·3t/40) + (-1)^t: the Nyquist tone has variance 1, the interior tone 1/2,
    # so the high fraction (Parseval weighting) is 1 / (1 + 1/2) = 2/3.
    t = np.arange(40)
    x = (np.cos(2 * np.pi * 3 * t / 40) + (-1.0) ** t)[:, None].astype(np.float32)
    fn = self.variant(metrics.hf_ratio, static_argnames=("hf_cutoff",))
    np.testing.assert_allclose(fn(x), 2 / 3, rtol=1e-5)

  def test_masked_prefix_is_exact_dft(self):
    # Bluestein length-n DFT of one padded buffer vs numpy's rfft of each prefix.
    rng = np.random.default_rng(2)
    x = rng.normal(size=(24, 2)).astype(np.float32)
    lengths = np.array([1, 2, 3, 10, 17, 24])
    got = np.asarray(
      jax.jit(jax.vmap(lambda m: metrics.hf_ratio(x, 0.4, mask=m)))(
        np.arange(24)[None] < lengths[:, None]
      )
    )
    assert np.isnan(got[0])  # one step: no non-DC bin
    for n, g in zip(lengths[1:], got[1:]):
      np.testing.assert_allclose(g, _np_hf_ratio(x[:n], 0.4), rtol=1e-4, err_msg=f"n={n}")


class SuccessRateTest(chex.TestCase):
  @chex.variants(with_jit=True, without_jit=True)
  def test_success_rate(self):
    fn = self.variant(metrics.success_rate)
    np.testing.assert_allclose(fn(jnp.array([1.0, 0.0, 1.0, 1.0])), 0.75)  # 3 / 4
    np.testing.assert_allclose(
      fn(jnp.array([1.0, 0.0, 1.0, 1.0]), jnp.array([1, 1, 0, 1])), 2 / 3
    )  # (1+0+1) / 3
    assert np.isnan(fn(jnp.array([1.0]), jnp.array([0])))


def test_chain_lengths_by_hand():
  # completed [0, 1, 5, 3]: Avg. Len 9 / 4 = 2.25; at least 1: 3 of 4; at least 3: 2 of 4;
  # at least 4 and 5: 1 of 4 (CALVIN's columns).
  out = metrics.chain_lengths(np.array([0, 1, 5, 3]), 5)
  assert float(out["avg_len"].mean()) == 2.25
  assert [float(out[f"len>={k}"].mean()) for k in range(1, 6)] == [0.75, 0.5, 0.5, 0.25, 0.25]
  with pytest.raises(ValueError, match="completed must lie in"):
    metrics.chain_lengths(np.array([6]), 5)
  with pytest.raises(ValueError, match="num_subtasks"):
    metrics.chain_lengths(np.array([1]), 0)
