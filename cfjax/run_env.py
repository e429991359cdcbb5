"""The run's env: its ``--env-options`` parsed, its physics backend resolved and stored, the
env built (``envs.make``). Functions of a :class:`cfjax.config.TrainConfig` (any object with
its ``env`` and ``env_options`` fields, and ``dataclasses.replace``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

TrainConfig = Any  # cfjax.config.TrainConfig (this module sits below it)


def options(c: TrainConfig) -> dict[str, Any]:
  """``--env-options`` as keyword arguments of ``envs.make``."""
  import envs  # pylint: disable=import-outside-toplevel

  try:
    return envs.parse_options(c.env_options)
  except ValueError as e:
    raise ValueError(f"--env-options: {e}") from None


def with_resolved_physics(c: TrainConfig, platform: str | None = None) -> TrainConfig:
  """``c`` with ``--env-options`` naming the physics backend the run uses: ``physics=auto``
  (or no ``physics``) resolved on this machine's JAX backend (``platform``, default
  ``jax.default_backend()``; :func:`envs.host_physics.resolve`), the other options as given.
  A new run stores this in config.json, so that its resume steps the same physics wherever it
  runs."""
  from envs import host_physics  # pylint: disable=import-outside-toplevel

  return _with_physics(c, host_physics.resolve(str(options(c).get("physics", "auto")), platform))


def with_stored_physics(c: TrainConfig) -> TrainConfig:
  """A stored run's config with its physics named: a config.json whose ``env_options`` name no
  ``physics`` was written before cfjax had a C MuJoCo backend, so that run stepped MJX."""
  return c if "physics" in options(c) else _with_physics(c, "mjx")


def _with_physics(c: TrainConfig, physics: str) -> TrainConfig:
  """``c`` with its ``--env-options``' physics item (if any) replaced by ``physics=PHYSICS``
  at the end, the other items as given."""
  import envs  # pylint: disable=import-outside-toplevel

  items = [
    item
    for item in envs.split_options(c.env_options)
    if item.partition("=")[0].strip() != "physics"
  ]
  return dataclasses.replace(c, env_options=",".join(items + [f"physics={physics}"]))


def check_env(c: TrainConfig) -> None:
  """Refuses an unknown ``--env`` or ``--env-options`` the env's config does not accept,
  naming them, without building the env."""
  import envs  # pylint: disable=import-outside-toplevel

  if c.env not in envs.registered():
    raise ValueError(
      f"--env={c.env!r} is not a registered env; choose one of {', '.join(envs.registered())}"
    )
  try:
    envs.config_with(c.env, **options(c))
  except (TypeError, ValueError) as e:
    raise ValueError(f"--env-options={c.env_options!r}: {e}") from None


def make(c: TrainConfig, **extra):
  """The run's env: ``envs.make(c.env, **options(c), **extra)`` (``extra`` wins)."""
  import envs  # pylint: disable=import-outside-toplevel

  return envs.make(c.env, **{**options(c), **extra})
