"""cfjax MJX environments and their registry.

``envs.make(name, **overrides)`` builds a registered env (a ``brax.envs.base.Env``,
unbatched and pure: ``jax.vmap`` batches it, ``jax.jit`` compiles it). Importing this
package sets the CPU XLA flag (through ``import cfjax``) and prints nothing.
"""

from __future__ import annotations

import importlib

import cfjax  # noqa: F401  (sets XLA_FLAGS before jax is imported)
from cfjax import _platform

_platform.import_mjx()  # silences the warp chatter before brax imports mjx

from envs.common import VOCAB, INSTRUCTION_LENGTH, tokenize, detokenize  # noqa: E402

# name -> (module, class name). Modules are imported lazily by make().
_REGISTRY: dict[str, tuple[str, str]] = {
    "arm_reach": ("envs.arm_reach", "ArmReach"),
    "arm_insert": ("envs.arm_insert", "ArmInsert"),
}


def registered() -> tuple[str, ...]:
  """Names that :func:`make` accepts."""
  return tuple(sorted(_REGISTRY))


def _module(name: str):
  if name not in _REGISTRY:
    raise ValueError(f"unknown env {name!r}; registered envs: {', '.join(registered())}")
  return importlib.import_module(_REGISTRY[name][0])


def default_config(name: str):
  """The env's default config (a frozen, validated dataclass)."""
  return _module(name).default_config()


def make(name: str, **overrides):
  """Builds env ``name`` with config fields replaced by ``overrides``.

  Raises:
    ValueError: unknown name (lists the registered ones) or unknown / invalid override
      (lists the allowed fields, or says what values are allowed).
  """
  module = _module(name)
  return getattr(module, _REGISTRY[name][1])(module.default_config(), **overrides)


__all__ = ["make", "registered", "default_config", "VOCAB", "INSTRUCTION_LENGTH", "tokenize",
           "detokenize"]
