"""A run's plan: what each stage needs, resolved once from the run's config.

:func:`cfjax.config.plan` turns a :class:`~cfjax.config.TrainConfig` into a :class:`RunPlan`
(the component configs, the executors, the rollout loop and every key); each stage of
:mod:`cfjax.pipeline` takes its own part (``plan.demos``, ``plan.bc``, ``plan.awac``,
``plan.eval``) and reads nothing else of the config.

Keys. Every key of a run derives from its seed through the named streams of :data:`STREAMS`
(``fold_in(PRNGKey(seed), STREAMS[name])``) and, inside a stage, through the named offsets of
:data:`STEP_OFFSETS` (``fold_in(stream, offset + step)``); evaluation resets derive from
``seed + EVAL_SEED_OFFSET``. The numbers are fixed: changing one changes every run.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import jax

from cfjax import awac as awac_lib
from cfjax import bc as bc_lib
from cfjax import chunking

# fold_in(PRNGKey(seed), STREAMS[name]).
STREAMS = {"demos": 1, "bc_init": 2, "bc": 3, "awac": 4, "bc_fit": 5}
# Keys inside a stream: fold_in(stream key, STEP_OFFSETS[name] + step or iteration). AWAC's
# init is iteration 0 of "awac/collect" (the first rollout is iteration 1).
STEP_OFFSETS = {"bc/update": 0, "awac/init": 0, "awac/collect": 0, "awac/update": 10_000}
# Evaluation runs on seed + EVAL_SEED_OFFSET (cfjax.evaluation.eval_keys derives its episodes),
# disjoint from every training stream and the same for every executor.
EVAL_SEED_OFFSET = 1_000_003


def stream_key(seed: int, name: str) -> jax.Array:
  """The PRNG key of stream ``name`` (:data:`STREAMS`) of a run with seed ``seed``."""
  if name not in STREAMS:
    raise ValueError(f"unknown seed stream {name!r}; streams: {', '.join(STREAMS)}")
  return jax.random.fold_in(jax.random.PRNGKey(seed), STREAMS[name])


def step_key(stream: jax.Array, name: str, step: int) -> jax.Array:
  """The key of ``step`` (an update or an iteration) under offset ``name`` of
  :data:`STEP_OFFSETS` in a stage's ``stream`` key."""
  if name not in STEP_OFFSETS:
    raise ValueError(f"unknown step offset {name!r}; offsets: {', '.join(STEP_OFFSETS)}")
  return jax.random.fold_in(stream, STEP_OFFSETS[name] + step)


def eval_seed(seed: int) -> int:
  """The evaluation seed of a run with training seed ``seed`` (held-out episodes)."""
  return int(seed) + EVAL_SEED_OFFSET


@dataclasses.dataclass(frozen=True, eq=False)
class DemoPlan:
  """The demonstrations stage.

  Attributes:
    env: the env's name (checked against a loaded file).
    env_options: the env's ``--env-options`` (the noisy expert's env copy is built with them).
    file: ``--demos`` (load this file), or ``""`` (run the env's expert).
    num_episodes: expert episodes to attempt (successes are kept).
    batch_size: expert episodes simulated in parallel.
    action_noise: std of the noise the expert's executed actions get (0 = none).
    loop: the expert rollout's loop, ``"host"`` or ``"scan"`` (``cfjax.data``).
    key: stream ``demos``.
  """

  env: str
  env_options: Mapping[str, Any]
  file: str
  num_episodes: int
  batch_size: int
  action_noise: float
  loop: str
  key: jax.Array


@dataclasses.dataclass(frozen=True, eq=False)
class BCPlan:
  """The BC stage.

  Attributes:
    config: the update's config (losses, history corruption, optimiser, updates per call).
    spec: the chunk geometry.
    steps: BC updates in all.
    ckpt_every: updates between checkpoints.
    init_key: stream ``bc_init`` (the networks' initialisation).
    key: stream ``bc``; update ``step`` draws :meth:`update_key`.
    fit_key: stream ``bc_fit``: the demonstration windows of the reported BC fit
      (:func:`cfjax.bc.fit_errors`).
  """

  config: bc_lib.BCConfig
  spec: chunking.ChunkSpec
  steps: int
  ckpt_every: int
  init_key: jax.Array
  key: jax.Array
  fit_key: jax.Array

  def update_key(self, step: int) -> jax.Array:
    """The key of the jitted call that starts at update ``step``."""
    return step_key(self.key, "bc/update", step)


@dataclasses.dataclass(frozen=True, eq=False)
class AWACPlan:
  """The AWAC stage.

  Attributes:
    config: the update's config (losses, optimisers, batch, updates per iteration).
    spec: the chunk geometry.
    iterations: rollout + update rounds (0 skips the stage).
    num_envs: episodes of each iteration's rollout.
    replay_episodes: the online replay's capacity in episodes.
    executor: the rollouts' executor (chunkflow at the run's own delay).
    noise_scale: the rollouts execute ``mean + noise_scale * std * ε``.
    loop: the rollouts' loop (``cfjax.rollouts.LOOPS``).
    key: stream ``awac``: :meth:`init_key`, :meth:`collect_key`, :meth:`update_key`.
  """

  config: awac_lib.AWACConfig
  spec: chunking.ChunkSpec
  iterations: int
  num_envs: int
  replay_episodes: int
  executor: chunking.Executor
  noise_scale: float
  loop: str
  key: jax.Array

  def init_key(self) -> jax.Array:
    return step_key(self.key, "awac/init", 0)

  def collect_key(self, iteration: int) -> jax.Array:
    """The rollout key of ``iteration`` (1, 2, ...)."""
    return step_key(self.key, "awac/collect", iteration)

  def update_key(self, iteration: int) -> jax.Array:
    """The key of ``iteration``'s updates."""
    return step_key(self.key, "awac/update", iteration)


@dataclasses.dataclass(frozen=True, eq=False)
class EvalPlan:
  """An evaluation: the executors on held-out episodes, the same resets for every one.

  Attributes:
    executors: ``{name: Executor}`` in table order.
    num_envs: held-out episodes per executor.
    seed: the evaluation seed (:func:`eval_seed` of the run's).
    jitter: control-delay jitter amplitude in ms, or None.
    loop: the rollouts' loop.
  """

  executors: Mapping[str, chunking.Executor]
  num_envs: int
  seed: int
  jitter: float | None
  loop: str

  def replace(self, **changes: Any) -> EvalPlan:
    """This plan with ``changes`` (e.g. other ``executors`` or ``num_envs``)."""
    return dataclasses.replace(self, **changes)


@dataclasses.dataclass(frozen=True, eq=False)
class RunPlan:
  """Everything a run's stages need (:func:`cfjax.config.plan`).

  Attributes:
    demos, bc, awac: the training stages' parts.
    eval: the final evaluation (every ``--eval-executors`` executor).
    bc_eval: the BC policy's evaluation (chunkflow, on the final evaluation's resets).
    loop: the rollout loop of every stage.
  """

  demos: DemoPlan
  bc: BCPlan
  awac: AWACPlan
  eval: EvalPlan
  bc_eval: EvalPlan
  loop: str
