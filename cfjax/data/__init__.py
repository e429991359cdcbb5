"""Demonstrations and replay: in-memory padded arrays, an HDF5 file format, batched generation,
chunk-pair sampling, and the AWAC stage's episodes and replay buffer (the data layer of
docs/architecture.md).

* :mod:`cfjax.data.demos`: :class:`DemoSet` (N episodes padded to T steps, with a ``length``
  per episode), :func:`make_demo_set`, :func:`check_demos`, :func:`select_episodes`.
* :mod:`cfjax.data.hdf5`: the on-disk format (robomimic's layout), :func:`save_demos` (atomic)
  and :func:`load_demos` (validating; :class:`DemoFormatError`, :class:`DemoFileNotFoundError`).
* :mod:`cfjax.data.generation`: :func:`generate_demos` rolls out an env's scripted expert,
  batched by ``vmap`` inside one jitted ``lax.scan`` over ``env.horizon`` control steps.
* :mod:`cfjax.data.pairs`: :func:`sample_chunk_pairs` cuts pairs of consecutive chunk windows
  (starts ``t - S`` and ``t``) for the supervised objective (docs/design.md §2).
* :mod:`cfjax.data.replay`: ``Episodes`` of executed actions, the ``Replay`` ring buffer and
  the AWAC samplers of transitions and chunk windows (docs/design.md §3); used as a module
  (``from cfjax.data import replay as replay_lib``), its names are not re-exported here.

The names below are re-exported so that ``from cfjax import data; data.load_demos(...)`` works.
"""

from cfjax import _platform  # noqa: F401  (sets XLA_FLAGS before jax is imported)

from cfjax.data.demos import FORMAT_VERSION, DemoSet, check_demos, make_demo_set, select_episodes
from cfjax.data.generation import DEMO_LOOPS, generate_demos, make_demo_rollout
from cfjax.data.hdf5 import (
  MAX_ABS_VALUE,
  DemoFileNotFoundError,
  DemoFormatError,
  load_demos,
  save_demos,
)
from cfjax.data.pairs import (
  ChunkPairBatch,
  make_chunk_pair_sampler,
  num_chunk_pairs,
  sample_chunk_pairs,
  slice_chunk_pair,
)
from cfjax.data import replay  # noqa: F401  (so that cfjax.data.replay is always loaded)

__all__ = [
  "FORMAT_VERSION",
  "DemoFormatError",
  "DemoFileNotFoundError",
  "DemoSet",
  "make_demo_set",
  "check_demos",
  "select_episodes",
  "save_demos",
  "load_demos",
  "make_demo_rollout",
  "generate_demos",
  "ChunkPairBatch",
  "slice_chunk_pair",
  "num_chunk_pairs",
  "sample_chunk_pairs",
  "make_chunk_pair_sampler",
  "DEMO_LOOPS",
  "MAX_ABS_VALUE",
]
