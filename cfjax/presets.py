"""The presets: sizes of a run per machine (``--preset``), and their per-env replacements.

``smoke`` is the test suite's end-to-end run, ``quick`` the smallest run through every stage
(``experiments.paper --quick``), ``cpu`` (the defaults) fits this project's 2-core CPU with C
MuJoCo physics, ``gpu`` one H100/H200. Flags given on the command line win over a preset.
"""

from __future__ import annotations

from typing import Any

from cfjax import executors as executors_lib

PRESETS_ORDER = ("smoke", "quick", "cpu", "gpu")

# Sizes per preset; flags given on the command line win. `cpu` (the defaults) fits this project's
# 2-core CPU in about 10 minutes with C MuJoCo physics; `smoke` is the test suite's end-to-end
# run; `gpu` is for one H100/H200.
PRESETS: dict[str, dict[str, Any]] = {
  "smoke": dict(
    num_demos=48,
    demo_batch=48,
    bc_steps=1000,
    bc_batch=64,
    hidden="128,128",
    awac_iters=1,
    awac_updates=20,
    awac_batch=64,
    num_envs=16,
    replay_episodes=64,
    eval_envs=16,
    log_every=50,
    ckpt_every=150,
  ),
  # The smallest run that goes through every stage: experiments.paper --quick (checks a
  # table's path; its numbers mean nothing). The demos run at the evaluation's and AWAC's batch
  # of 4, so one compiled env step serves them all.
  "quick": dict(
    num_demos=8,
    demo_batch=4,
    bc_steps=40,
    bc_batch=16,
    hidden="32,32",
    awac_iters=1,
    awac_updates=4,
    awac_batch=16,
    num_envs=4,
    replay_episodes=8,
    eval_envs=4,
    log_every=20,
    ckpt_every=40,
  ),
  "cpu": dict(),
  "gpu": dict(
    num_demos=4096,
    demo_batch=4096,
    bc_steps=20000,
    bc_batch=1024,
    awac_iters=5,
    awac_updates=300,
    awac_batch=2048,
    num_envs=4096,
    replay_episodes=16384,
    eval_envs=1024,
    log_every=1000,
    ckpt_every=5000,
  ),
}


# Per-env replacements of a preset's sizes (flags given on the command line still win). A
# chained env's episodes are 250 control steps (arm_chain: 5 subtasks of up to 50), three times
# arm_insert's 80: the `cpu` sizes keep a run within 30 minutes on the 2-core CPU.
ENV_PRESETS: dict[str, dict[str, dict[str, Any]]] = {
  "arm_chain": {
    "smoke": dict(num_demos=8, demo_batch=8, eval_envs=4, num_envs=4, replay_episodes=8),
    "cpu": dict(
      num_demos=192,
      demo_batch=96,
      awac_iters=1,
      num_envs=32,
      replay_episodes=64,
      eval_envs=64,
      eval_executors=",".join(executors_lib.names(core=True)),
    ),
    "gpu": dict(eval_executors=",".join(executors_lib.names(core=True))),
  },
}


def preset_values(preset: str, env: str) -> dict[str, Any]:
  """The sizes preset ``preset`` gives env ``env``: :data:`PRESETS` <- :data:`ENV_PRESETS`."""
  if preset not in PRESETS:
    raise ValueError(f"preset must be one of {PRESETS_ORDER}, got {preset!r}")
  return {**PRESETS[preset], **ENV_PRESETS.get(env, {}).get(preset, {})}
