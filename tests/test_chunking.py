"""Tests for cfjax.chunking: geometry, weights, blend, executors (docs/design.md §1)."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cfjax  # noqa: F401  (XLA flags before jax use)
from cfjax import chunking
from cfjax.chunking import ChunkSpec


def _ramp_chunks(num_chunks, length):
  """c_k[j] = 10 k + j, A = 1: every entry names its chunk and index."""
  k = np.arange(num_chunks)[:, None]
  j = np.arange(length)[None, :]
  return (10.0 * k + j).astype(np.float32)[..., None]


# --------------------------------------------------------------------------- ChunkSpec


@pytest.mark.parametrize(
  "kwargs",
  [
    dict(L=5, O=5),  # O >= L
    dict(L=5, O=7),  # O > L
    dict(L=0, O=0),  # L < 1
    dict(L=-3, O=0),  # negative L
    dict(L=5, O=-1),  # negative O
    dict(L=5, O=2, d=-1),  # negative d
    dict(L=10, O=9, d=2),  # d > S = 1
    dict(L=10, O=1, d=2),  # d > O = 1 (S = 9)
    dict(L=10.0, O=8),  # non-int L
    dict(L=10, O="8"),  # non-int O
    dict(L=10, O=8, d=1.0),  # non-int d
    dict(L=10, O=True),  # bool is not an int here
  ],
)
def test_chunk_spec_rejects_invalid(kwargs):
  with pytest.raises(ValueError, match="ChunkSpec"):
    ChunkSpec(**kwargs)


def test_chunk_spec_valid_and_hashable():
  spec = ChunkSpec(10, 8, 2)
  assert (spec.L, spec.O, spec.d, spec.S) == (10, 8, 2, 2)
  assert hash(spec) == hash(ChunkSpec(10, 8, 2)) and spec == ChunkSpec(L=10, O=8, d=2)
  assert ChunkSpec(10, 8, 2) != ChunkSpec(10, 8, 1)
  ChunkSpec(4, 2, 2)  # d = S = O is allowed
  ChunkSpec(3, 0)  # O = 0 (no overlap)


# --------------------------------------------------------------------------- zones and weights


def test_zone_masks_partition_the_chunk():
  spec = ChunkSpec(10, 8, 2)
  frozen, editable, future = (
    chunking.frozen_mask(spec),
    chunking.editable_mask(spec),
    chunking.future_mask(spec),
  )
  assert frozen.dtype == bool and frozen.shape == (10,)
  np.testing.assert_array_equal(np.flatnonzero(frozen), [0, 1])
  np.testing.assert_array_equal(np.flatnonzero(editable), [2, 3, 4, 5, 6, 7])
  np.testing.assert_array_equal(np.flatnonzero(future), [8, 9])
  np.testing.assert_array_equal(frozen.astype(int) + editable + future, np.ones(10))
  # d = 0 and O = 0: no frozen zone; O = 0: everything is future.
  assert not chunking.frozen_mask(ChunkSpec(10, 8)).any()
  assert chunking.future_mask(ChunkSpec(4, 0)).all()


def test_blend_weights_paper_default():
  spec = ChunkSpec(10, 8)
  w = chunking.blend_weights(spec)
  assert w.dtype == np.float32 and w.shape == (8,)
  # Paper Eq. overlap_weight: w_j = j / (O - 1) = j / 7.
  np.testing.assert_allclose(w, [0, 1 / 7, 2 / 7, 3 / 7, 4 / 7, 5 / 7, 6 / 7, 1], atol=1e-7)
  # Full-chunk view: the future zone [8, 10) takes the new chunk, weight 1.
  np.testing.assert_allclose(
    chunking.chunk_weights(spec), [0, 1 / 7, 2 / 7, 3 / 7, 4 / 7, 5 / 7, 6 / 7, 1, 1, 1], atol=1e-7
  )


def test_blend_weights_edge_cases():
  np.testing.assert_array_equal(chunking.blend_weights(ChunkSpec(5, 1)), [0.0])  # O = 1: w_0 = 0
  assert chunking.blend_weights(ChunkSpec(5, 0)).shape == (0,)  # O = 0: empty
  np.testing.assert_array_equal(chunking.chunk_weights(ChunkSpec(3, 0)), [1, 1, 1])
  np.testing.assert_allclose(chunking.blend_weights(ChunkSpec(3, 2)), [0, 1])


def test_blend_weights_with_delay():
  # L=10, O=8, d=2: 0 on frozen [0, 2); (j - 2) / (8 - 1 - 2) = (j - 2) / 5 on [2, 8).
  np.testing.assert_allclose(
    chunking.blend_weights(ChunkSpec(10, 8, 2)), [0, 0, 0, 0.2, 0.4, 0.6, 0.8, 1.0], atol=1e-7
  )
  # One editable entry (O - 1 - d = 0): its weight is 0, as the paper's O = 1 case.
  np.testing.assert_array_equal(chunking.blend_weights(ChunkSpec(10, 2, 1)), [0, 0])
  # d = O: the whole overlap is frozen.
  np.testing.assert_array_equal(chunking.blend_weights(ChunkSpec(4, 2, 2)), [0, 0])


def test_cosine_weights():
  w = chunking.blend_weights(ChunkSpec(10, 8), "cosine")
  # w_j = (1 - cos(pi j / 7)) / 2; j = 1: (1 - 0.9009688679) / 2 = 0.0495155660.
  np.testing.assert_allclose(w[[0, 1, 7]], [0.0, 0.0495155660, 1.0], atol=1e-7)
  np.testing.assert_allclose(w + w[::-1], np.ones(8), atol=1e-6)  # raised cosine is symmetric
  assert np.all(np.diff(w) > 0)
  wd = chunking.blend_weights(ChunkSpec(10, 8, 2), "cosine")
  np.testing.assert_allclose(wd[:3], 0.0, atol=1e-7)
  # j = 3, d = 2: r = 1/5, (1 - cos(pi/5)) / 2 = (1 - 0.8090169944) / 2 = 0.0954915028.
  np.testing.assert_allclose(wd[3], 0.0954915028, atol=1e-7)
  assert wd[-1] == 1.0


def test_unknown_schedule_lists_allowed():
  with pytest.raises(ValueError, match="linear.*cosine"):
    chunking.blend_weights(ChunkSpec(10, 8), "step")


# --------------------------------------------------------------------------- blend, seam


class BlendTest(chex.TestCase):
  @chex.variants(with_jit=True, without_jit=True)
  def test_seam_discrepancy_by_hand(self):
    spec = ChunkSpec(4, 3)  # S = 1
    prev = jnp.array([[1.0], [2.0], [3.0], [4.0]])
    new = jnp.array([[10.0], [20.0], [30.0], [40.0]])
    fn = self.variant(chunking.seam_discrepancy, static_argnums=2)
    # new[0:3] - prev[1:4] = (10-2, 20-3, 30-4).
    np.testing.assert_allclose(fn(prev, new, spec), [[8.0], [17.0], [26.0]])
    assert fn(prev, new, ChunkSpec(4, 0)).shape == (0, 1)

  @chex.variants(with_jit=True, without_jit=True)
  def test_blend_by_hand(self):
    spec = ChunkSpec(4, 3)  # S = 1, w = (0, 1/2, 1)
    prev = jnp.array([[1.0, -1.0], [2.0, -2.0], [3.0, -3.0], [4.0, -4.0]])
    new = jnp.array([[10.0, 0.0], [20.0, 0.0], [30.0, 0.0], [40.0, 0.0]])
    fn = self.variant(chunking.blend, static_argnums=(2, 3))
    # j=0: 0*10 + 1*prev[1] = 2; j=1: .5*20 + .5*prev[2] = 11.5; j=2: 30; j=3 (future): 40.
    # Second column: prev[j+1] weighted by (1, 1/2, 0): -2, -1.5, 0, 0.
    np.testing.assert_allclose(
      fn(prev, new, spec, "linear"), [[2.0, -2.0], [11.5, -1.5], [30.0, 0.0], [40.0, 0.0]]
    )
    # Cosine with O = 3: r = (0, 1/2, 1) -> w = (0, 1/2, 1), the same values here.
    np.testing.assert_allclose(
      fn(prev, new, spec, "cosine"), fn(prev, new, spec, "linear"), atol=1e-6
    )

  @chex.variants(with_jit=True, without_jit=True)
  def test_blend_no_overlap_is_raw(self):
    spec = ChunkSpec(3, 0)
    prev = jnp.full((3, 2), jnp.nan)  # never read
    new = jnp.arange(6.0).reshape(3, 2)
    out = self.variant(chunking.blend, static_argnums=(2, 3))(prev, new, spec, "linear")
    np.testing.assert_array_equal(out, new)

  @chex.variants(with_jit=True, without_jit=True)
  def test_blend_frozen_zone(self):
    spec = ChunkSpec(5, 3, 1)  # S = 2; w = (0, 0, 1): editable [1, 3) has r = (j - 1) / 1.
    prev = jnp.arange(5.0)[:, None]
    new = (10.0 + jnp.arange(5.0))[:, None]
    plan = (100.0 + jnp.arange(5.0))[:, None]
    fn = self.variant(lambda p, n, f: chunking.blend(p, n, spec, frozen_from=f))
    # j=0 frozen: plan[0+S] = 102; j=1: w=0 -> prev[3] = 3; j=2: w=1 -> 12; future 13, 14.
    np.testing.assert_allclose(fn(prev, new, plan)[:, 0], [102, 3, 12, 13, 14])
    # Without frozen_from the frozen zone takes prev[0+S] = 2 (its weight is 0).
    np.testing.assert_allclose(fn(prev, new, None)[:, 0], [2, 3, 12, 13, 14])

  @chex.variants(with_jit=True, without_jit=True)
  def test_blend_vmaps_over_pairs(self):
    spec = ChunkSpec(10, 8)
    key_prev, key_new = jax.random.split(jax.random.PRNGKey(0))
    prev = jax.random.normal(key_prev, (5, 10, 3))
    new = jax.random.normal(key_new, (5, 10, 3))
    out = self.variant(jax.vmap(lambda p, n: chunking.blend(p, n, spec)))(prev, new)
    w = chunking.chunk_weights(spec)[None, :, None]
    shifted = np.concatenate([np.asarray(prev)[:, 2:], np.zeros((5, 2, 3))], axis=1)
    np.testing.assert_allclose(out, w * new + (1 - w) * shifted, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
  "prev_shape,new_shape",
  [
    ((4, 1), (4, 2)),  # action sizes differ
    ((5, 1), (5, 1)),  # wrong L
    ((4,), (4,)),  # rank 1
    ((4, 1), (3, 1)),  # L differs
  ],
)
def test_blend_shape_errors_name_the_shapes(prev_shape, new_shape):
  spec = ChunkSpec(4, 3)
  with pytest.raises(ValueError, match=r"\("):
    chunking.blend(np.zeros(prev_shape), np.zeros(new_shape), spec)
  with pytest.raises(ValueError, match="shape"):
    chunking.seam_discrepancy(np.zeros(prev_shape), np.zeros(new_shape), spec)


def test_blend_rejects_bad_frozen_from_and_spec():
  spec = ChunkSpec(4, 3)
  with pytest.raises(ValueError, match="frozen_from"):
    chunking.blend(np.zeros((4, 1)), np.zeros((4, 1)), spec, frozen_from=np.zeros((4, 2)))
  with pytest.raises(ValueError, match="ChunkSpec"):
    chunking.blend(np.zeros((4, 1)), np.zeros((4, 1)), (4, 3))


# --------------------------------------------------------------------------- numpy references


def _ref_weights(spec, schedule):
  """Weight on the new chunk per position j < O, straight from docs/design.md §1."""
  w = np.zeros(spec.O)
  for j in range(spec.d, spec.O):
    r = (j - spec.d) / (spec.O - 1 - spec.d) if spec.O - 1 - spec.d > 0 else 0.0
    w[j] = r if schedule == "linear" else 0.5 * (1 - math.cos(math.pi * r))
  return w


def _ref_plan_stream(chunks, spec, mode, num_steps, against="raw", schedule="linear"):
  """Plain loop: plan_k zone by zone, commit plan_k[0:S]; mode in {latest, blend}."""
  length, overlap, stride, delay = spec.L, spec.O, spec.S, spec.d
  w = _ref_weights(spec, schedule)
  out, plan = [], None
  for k in range(len(chunks)):
    c = chunks[k]
    if k == 0:
      new_plan = c.copy()
    else:
      new_plan = np.empty_like(c)
      ref = chunks[k - 1] if against == "raw" else plan
      for j in range(length):
        if j < delay:
          new_plan[j] = plan[stride + j]
        elif j < overlap and mode == "blend":
          new_plan[j] = w[j] * c[j] + (1 - w[j]) * ref[stride + j]
        else:
          new_plan[j] = c[j]
    plan = new_plan
    out.extend(plan[:stride])
    if len(out) >= num_steps:
      break
  return np.array(out[:num_steps])


def _ref_ensemble_stream(chunks, spec, m, num_steps):
  """ACT temporal ensemble from its definition: chunk queried at t' (one per step)."""
  out = []
  for t in range(num_steps):
    sources = [
      tq for tq in range(t + 1) if t - tq < spec.L and (tq == 0 or tq + spec.d <= t)
    ]  # oldest first
    w = np.exp(-m * np.arange(len(sources)))
    w = w / w.sum()
    out.append(sum(wi * chunks[tq][t - tq] for wi, tq in zip(w, sources)))
  return np.array(out)


def _ref_ema(x, alpha):
  y = np.empty_like(x)
  y[0] = x[0]
  for t in range(1, len(x)):
    y[t] = (1 - alpha) * y[t - 1] + alpha * x[t]
  return y


def _reference(name, options, chunks, spec, num_steps):
  if name in ("none", "latest"):
    return _ref_plan_stream(chunks, spec, "latest", num_steps)
  if name == "blend":
    return _ref_plan_stream(
      chunks,
      spec,
      "blend",
      num_steps,
      options.get("blend_against", "raw"),
      options.get("schedule", "linear"),
    )
  if name == "temporal_ensemble":
    return _ref_ensemble_stream(chunks, spec, options.get("m", 0.01), num_steps)
  if name == "ema":
    return _ref_ema(_ref_plan_stream(chunks, spec, "latest", num_steps), options["alpha"])
  if name == "blend_ema":
    return _ref_ema(
      _ref_plan_stream(
        chunks,
        spec,
        "blend",
        num_steps,
        options.get("blend_against", "raw"),
        options.get("schedule", "linear"),
      ),
      options["alpha"],
    )
  raise AssertionError(name)


_EXECUTE = jax.jit(
  jax.vmap(chunking.execute_chunks, in_axes=(None, 0, None)), static_argnums=(0, 2)
)

_REFERENCE_CASES = [
  ("none", {}, ChunkSpec(3, 0)),
  ("latest", {}, ChunkSpec(6, 4)),
  ("latest", {}, ChunkSpec(6, 4, 2)),
  ("blend", {}, ChunkSpec(6, 4)),
  ("blend", {}, ChunkSpec(6, 4, 2)),
  ("blend", {"blend_against": "plan", "schedule": "cosine"}, ChunkSpec(6, 4)),
  ("blend", {"blend_against": "plan"}, ChunkSpec(7, 5, 1)),
  ("temporal_ensemble", {"m": 0.3}, ChunkSpec(5, 3)),
  ("temporal_ensemble", {"m": 0.3}, ChunkSpec(5, 3, 2)),
  ("ema", {"alpha": 0.4}, ChunkSpec(6, 4, 1)),
  ("blend_ema", {"alpha": 0.4}, ChunkSpec(6, 4)),
  ("blend_ema", {"alpha": 0.4, "blend_against": "plan"}, ChunkSpec(6, 4, 2)),
]


@pytest.mark.parametrize(
  "name,options,spec",
  _REFERENCE_CASES,
  ids=[f"{n}-{'-'.join(map(str, o.values()))}-L{s.L}O{s.O}d{s.d}" for n, o, s in _REFERENCE_CASES],
)
def test_executor_matches_numpy_loop(name, options, spec):
  ex = chunking.make_executor(name, spec, **options)
  num_steps = 13  # not a multiple of S: the last chunk is cut short
  num_chunks = chunking.num_queries(ex, num_steps)
  chunks = np.random.default_rng(0).normal(size=(3, num_chunks, spec.L, 2)).astype(np.float32)
  got = _EXECUTE(ex, chunks, num_steps)  # vmapped over 3 streams
  assert got.shape == (3, num_steps, 2)
  for b in range(3):
    np.testing.assert_allclose(
      got[b], _reference(name, options, chunks[b], spec, num_steps), rtol=1e-5, atol=1e-5
    )


# --------------------------------------------------------------------------- executors by hand


class ExecutorTest(chex.TestCase):
  def _run(self, ex, chunks, num_steps):
    fn = self.variant(chunking.execute_chunks, static_argnums=(0, 2))
    return np.asarray(fn(ex, jnp.asarray(chunks), num_steps))

  @chex.variants(with_jit=True, without_jit=True)
  def test_blend_raw_vs_plan_by_hand(self):
    spec = ChunkSpec(4, 3)  # S = 1, w = (0, 1/2, 1); c_k[j] = 10 k + j
    chunks = _ramp_chunks(4, 4)
    # plan_0 = c_0 -> a_0 = 0. plan_1 = (c_0[1], .5*11 + .5*c_0[2], 12, 13) = (1, 6.5, 12, 13).
    # raw:  plan_2[0] = c_1[1] = 11,  plan_3[0] = c_2[1] = 21.
    # plan: plan_2 = (plan_1[1], .5*21 + .5*plan_1[2], ...) = (6.5, 16.5, ...);
    #       plan_3[0] = plan_2[1] = 16.5.
    raw = self._run(chunking.make_executor("blend", spec), chunks, 4)
    np.testing.assert_allclose(raw[:, 0], [0, 1, 11, 21])
    plan = self._run(chunking.make_executor("blend", spec, blend_against="plan"), chunks, 4)
    np.testing.assert_allclose(plan[:, 0], [0, 1, 6.5, 16.5])

  @chex.variants(with_jit=True, without_jit=True)
  def test_frozen_zone_by_hand(self):
    spec = ChunkSpec(5, 3, 1)  # S = 2, d = 1; blend w = (0, 0, 1); c_k[j] = 10 k + j
    chunks = _ramp_chunks(3, 5)
    # latest: plan_1 = (plan_0[2], c_1[1], ...) = (2, 11, ...); plan_2 = (plan_1[2], c_2[1]) =
    # (12, 21): executed 0, 1 | 2, 11 | 12, 21.
    latest = self._run(chunking.make_executor("latest", spec), chunks, 6)
    np.testing.assert_allclose(latest[:, 0], [0, 1, 2, 11, 12, 21])
    # blend: plan_1 = (plan_0[2], 0*11 + 1*c_0[3], ...) = (2, 3, ...); plan_2 = (plan_1[2] = 12,
    # c_1[3] = 13): executed 0, 1 | 2, 3 | 12, 13.
    blended = self._run(chunking.make_executor("blend", spec), chunks, 6)
    np.testing.assert_allclose(blended[:, 0], [0, 1, 2, 3, 12, 13])

  @chex.variants(with_jit=True, without_jit=True)
  def test_no_overlap_streams_are_raw(self):
    spec = ChunkSpec(3, 0)
    chunks = np.random.default_rng(1).normal(size=(4, 3, 2)).astype(np.float32)
    raw_stream = chunks.reshape(12, 2)[:11]
    for name in ("none", "latest", "blend"):
      np.testing.assert_array_equal(
        self._run(chunking.make_executor(name, spec), chunks, 11), raw_stream
      )

  @chex.variants(with_jit=True, without_jit=True)
  def test_temporal_ensemble_by_hand(self):
    spec = ChunkSpec(3, 1)
    chunks = np.array([[3, 6, 7], [9, 14, 0], [28, 3, 0], [29, 0, 0]], np.float32)[..., None]
    ex = chunking.make_executor("temporal_ensemble", spec, m=math.log(2))
    assert ex.query_period == 1
    # m = ln 2: weights exp(-m i') = 1, 1/2, 1/4 from the oldest prediction on.
    # t=0: c_0[0] = 3.  t=1: (1*c_0[1] + .5*c_1[0]) / 1.5 = (6 + 4.5) / 1.5 = 7.
    # t=2: three predictions, normalised 4/7, 2/7, 1/7: 4/7*7 + 2/7*14 + 1/7*28 = 4 + 4 + 4 = 12.
    # t=3: c_0 has expired (age 3 = L): (1*c_1[2] + .5*c_2[1] + .25*c_3[0]) / 1.75
    #      = (0 + 1.5 + 7.25) / 1.75 = 5.
    np.testing.assert_allclose(self._run(ex, chunks, 4)[:, 0], [3, 7, 12, 5], rtol=1e-6)
    # d = 1: a chunk queried at t' >= 1 is usable from t' + 1; the first one at once.
    # t=0: 3; t=1: c_0[1] = 6; t=2: (1*7 + .5*14) / 1.5 = 28/3; t=3: (1*0 + .5*3) / 1.5 = 1.
    ex_d = chunking.make_executor("temporal_ensemble", ChunkSpec(3, 1, 1), m=math.log(2))
    np.testing.assert_allclose(self._run(ex_d, chunks, 4)[:, 0], [3, 6, 28 / 3, 1], rtol=1e-6)
    # m = 0: plain average; t=2: (7 + 14 + 28) / 3.
    ex_0 = chunking.make_executor("temporal_ensemble", spec, m=0.0)
    np.testing.assert_allclose(self._run(ex_0, chunks, 3)[2, 0], 49 / 3, rtol=1e-6)

  @chex.variants(with_jit=True, without_jit=True)
  def test_temporal_ensemble_every_stride_by_hand(self):
    # query_every="stride": a chunk every S = 2 steps (the plan executors' query rate).
    spec = ChunkSpec(4, 2)
    chunks = np.array([[1, 2, 3, 4], [10, 20, 30, 40], [100, 200, 300, 400]], np.float32)[..., None]
    ex = chunking.make_executor("temporal_ensemble", spec, m=0.0, query_every="stride")
    assert ex.query_period == 2
    # m = 0: plain averages. t=0,1: c_0[0], c_0[1] = 1, 2. t=2: (c_0[2] + c_1[0]) / 2 = 6.5;
    # t=3: (4 + 20) / 2 = 12. t=4: c_0 expired (age 4 = L): (30 + 100) / 2 = 65;
    # t=5: (40 + 200) / 2 = 120.
    np.testing.assert_allclose(self._run(ex, chunks, 6)[:, 0], [1, 2, 6.5, 12, 65, 120])
    with self.assertRaisesRegex(ValueError, "query_every"):
      chunking.make_executor("temporal_ensemble", spec, query_every="sometimes")

  @chex.variants(with_jit=True, without_jit=True)
  def test_ema_by_hand(self):
    # O = 0: latest = raw stream x = (0, 1, 1, 1); alpha = 0.5 (weight on the new action):
    # y = 0, .5*0 + .5*1 = .5, .5*.5 + .5 = .75, .5*.75 + .5 = .875.
    chunks = np.array([[0, 1], [1, 1]], np.float32)[..., None]
    ex = chunking.make_executor("ema", ChunkSpec(2, 0), alpha=0.5)
    np.testing.assert_allclose(self._run(ex, chunks, 4)[:, 0], [0, 0.5, 0.75, 0.875])
    # alpha = 1 is no filter.
    ex_1 = chunking.make_executor("ema", ChunkSpec(2, 0), alpha=1.0)
    np.testing.assert_allclose(self._run(ex_1, chunks, 4)[:, 0], [0, 1, 1, 1])

  @chex.variants(with_jit=True, without_jit=True)
  def test_blend_ema_by_hand(self):
    # Blend stream of test_blend_raw_vs_plan_by_hand: x = (0, 1, 11, 21); alpha = 0.5:
    # y = 0, .5, .5*.5 + .5*11 = 5.75, .5*5.75 + .5*21 = 13.375.
    ex = chunking.make_executor("blend_ema", ChunkSpec(4, 3), alpha=0.5)
    np.testing.assert_allclose(self._run(ex, _ramp_chunks(4, 4), 4)[:, 0], [0, 0.5, 5.75, 13.375])

  @chex.variants(with_jit=True, without_jit=True)
  def test_update_act_vmapped_over_streams(self):
    spec = ChunkSpec(6, 4, 2)
    num_streams, num_steps = 2, 5  # 3 blend queries (2 seams), 5 ensemble queries
    for ex in (
      chunking.make_executor("blend_ema", spec, alpha=0.6),
      chunking.make_executor("temporal_ensemble", spec, m=0.2),
    ):
      num_chunks = chunking.num_queries(ex, num_steps)
      chunks = (
        np.random.default_rng(2)
        .normal(size=(num_streams, num_chunks, spec.L, 2))
        .astype(np.float32)
      )
      update = self.variant(jax.vmap(ex.update))
      act = self.variant(jax.vmap(ex.act))
      state = jax.vmap(lambda _, ex=ex: ex.init(2))(jnp.arange(num_streams))
      actions = []
      for t in range(num_steps):
        if t % ex.query_period == 0:
          state = update(state, jnp.asarray(chunks[:, t // ex.query_period]))
        state, a = act(state)
        assert a.shape == (num_streams, 2)
        actions.append(np.asarray(a))
      actions = np.stack(actions, axis=1)
      for b in range(num_streams):
        np.testing.assert_allclose(
          actions[b],
          _reference(ex.name, ex.config(), chunks[b], spec, num_steps),
          rtol=1e-5,
          atol=1e-5,
        )


def test_executor_metadata():
  spec = ChunkSpec(10, 8, 2)
  ex = chunking.make_executor("blend", spec)
  assert (ex.name, ex.spec, ex.query_period) == ("blend", spec, 2)
  assert ex.config() == {
    "name": "blend",
    "L": 10,
    "O": 8,
    "d": 2,
    "query_period": 2,
    "blend_against": "raw",
    "schedule": "linear",
  }
  assert chunking.make_executor("temporal_ensemble", spec).m == 0.01  # ACT's default
  assert chunking.make_executor("ema", spec).alpha == chunking.DEFAULT_EMA_ALPHA
  assert hash(ex) == hash(chunking.make_executor("blend", spec))  # static-arg friendly
  assert set(chunking.kind_names()) == {
    "none",
    "latest",
    "blend",
    "temporal_ensemble",
    "ema",
    "blend_ema",
    "rtc",
    "rtc_train",
    "bid",
  }
  assert chunking.make_executor("rtc", spec).proposal == "rtc" and ex.proposal is None
  assert chunking.make_executor("rtc_train", spec).proposal == "prefix"
  state = ex.init(3)
  assert state.chunks.shape == (1, 10, 3) and state.raw.shape == (10, 3)
  assert chunking.make_executor("temporal_ensemble", spec).init(3).chunks.shape == (10, 10, 3)


@pytest.mark.parametrize(
  "name,options,match",
  [
    ("bogus", {}, "temporal_ensemble"),  # unknown name lists the names
    ("ema", {"alpha": 0.0}, r"alpha.*\(0, 1\]"),
    ("ema", {"alpha": 1.5}, r"alpha.*\(0, 1\]"),
    ("blend_ema", {"alpha": -0.1}, r"alpha.*\(0, 1\]"),
    ("ema", {"alpha": float("nan")}, "alpha"),
    ("ema", {"alpha": True}, "alpha"),
    ("ema", {"alpha": "0.3"}, "alpha"),
    ("temporal_ensemble", {"m": -1.0}, "m .*>= 0"),
    ("temporal_ensemble", {"m": float("inf")}, "m must be finite"),
    ("blend", {"blend_against": "latest"}, "blend_against.*raw.*plan"),
    ("blend_ema", {"schedule": "step"}, "linear.*cosine"),
    ("latest", {"alpha": 0.3}, "unknown options"),
    ("blend", {"m": 0.1}, "unknown options"),
  ],
)
def test_make_executor_rejects_bad_options(name, options, match):
  with pytest.raises(ValueError, match=match):
    chunking.make_executor(name, ChunkSpec(10, 8), **options)


def test_none_requires_no_overlap():
  with pytest.raises(ValueError, match="latest"):
    chunking.make_executor("none", ChunkSpec(10, 8))
  with pytest.raises(ValueError, match="ChunkSpec"):
    chunking.make_executor("blend", (10, 8))


def test_executor_input_errors():
  ex = chunking.make_executor("blend", ChunkSpec(4, 2))
  with pytest.raises(ValueError, match="action_size"):
    ex.init(0)
  state = ex.init(2)
  with pytest.raises(ValueError, match=r"\(4, 3\)"):
    ex.update(state, jnp.zeros((4, 3)))
  with pytest.raises(ValueError, match=r"\(5, 2\)"):
    ex.update(state, jnp.zeros((5, 2)))
  with pytest.raises(ValueError, match="state.chunks"):
    chunking.make_executor("temporal_ensemble", ChunkSpec(4, 2)).act(state)


def test_execute_chunks_needs_enough_chunks():
  ex = chunking.make_executor("blend", ChunkSpec(10, 8))  # S = 2: 7 steps need 4 queries
  with pytest.raises(ValueError, match="K >= 4.*K=3"):
    chunking.execute_chunks(ex, np.zeros((3, 10, 1)), 7)
  te = chunking.make_executor("temporal_ensemble", ChunkSpec(10, 8))  # one query per step
  with pytest.raises(ValueError, match="K >= 5"):
    chunking.execute_chunks(te, np.zeros((4, 10, 1)), 5)
  with pytest.raises(ValueError, match=r"\[K, L=10, A\]"):
    chunking.execute_chunks(ex, np.zeros((4, 9, 1)), 7)
  with pytest.raises(ValueError, match="num_steps"):
    chunking.execute_chunks(ex, np.zeros((4, 10, 1)), -1)


def test_prediction_ages_by_hand():
  # none (L = 4, O = 0): chunk k covers t = 4k..4k+3, so age = t mod 4.
  none = chunking.make_executor("none", ChunkSpec(4, 0))
  np.testing.assert_allclose(chunking.prediction_ages(none, 8), [0, 1, 2, 3, 0, 1, 2, 3])
  # blend against raw, L = 10, O = 8 (S = 2): w = j / 7 for j < 8. Step t_k + j (j < 2) mixes
  # c_k (age j, weight w_j) with c_{k-1} (age j + 2): j = 0: 2; j = 1: 1/7 + 6/7 * 3 = 19/7.
  blend = chunking.make_executor("blend", ChunkSpec(10, 8))
  ages = chunking.prediction_ages(blend, 8)
  np.testing.assert_allclose(ages[:2], [0, 1])  # the first chunk alone
  np.testing.assert_allclose(ages[2:], [2, 19 / 7] * 3, rtol=1e-6)
  # latest: always the newest chunk, age = t mod S.
  latest = chunking.make_executor("latest", ChunkSpec(10, 8))
  np.testing.assert_allclose(chunking.prediction_ages(latest, 6), [0, 1] * 3)
  # Temporal ensemble, every step, m = 0, L = 3: from t = 2 on, an equal average of the
  # predictions made 0, 1 and 2 steps ago: age 1. t = 0: 0; t = 1: (1 + 0) / 2 = 0.5.
  te = chunking.make_executor("temporal_ensemble", ChunkSpec(3, 1), m=0.0)
  np.testing.assert_allclose(chunking.prediction_ages(te, 5), [0, 0.5, 1, 1, 1], rtol=1e-6)
