"""cfjax MJX environments and their registry.

``envs.make(name, **overrides)`` builds a registered env (a ``brax.envs.base.Env``,
unbatched and pure: ``jax.vmap`` batches it, ``jax.jit`` compiles it). Importing this
package sets the CPU XLA flag (through ``import cfjax``) and prints nothing.
"""

from __future__ import annotations

import ast
import importlib
from typing import Any, Iterable

import cfjax  # noqa: F401  (sets XLA_FLAGS before jax is imported)
from cfjax import _platform

_platform.import_mjx()  # silences the warp chatter before brax imports mjx

from envs.common import VOCAB, INSTRUCTION_LENGTH, tokenize, detokenize  # noqa: E402

# name -> (module, class name). Modules are imported lazily by make().
_REGISTRY: dict[str, tuple[str, str]] = {
  "arm_reach": ("envs.arm_reach", "ArmReach"),
  "arm_insert": ("envs.arm_insert", "ArmInsert"),
  "arm_chain": ("envs.arm_chain", "ArmChain"),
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


def config_with(name: str, **overrides):
  """The default config of env ``name`` with ``overrides`` applied and validated, without
  building its MJX model (how a run checks ``--env-options`` before it starts)."""
  from envs import common  # pylint: disable=import-outside-toplevel

  return common.replace_config(default_config(name), overrides)


def split_options(text: str) -> list[str]:
  """Splits ``text`` at the commas outside brackets: ``a=1,b=(2,3)`` -> ``[a=1, b=(2,3)]``."""
  parts, depth, current = [], 0, []
  for ch in text:
    depth += ch in "([{"
    depth -= ch in ")]}"
    if ch == "," and depth == 0:
      parts.append("".join(current))
      current = []
    else:
      current.append(ch)
  parts.append("".join(current))
  return [p.strip() for p in parts if p.strip()]


def parse_options(options: str | Iterable[str]) -> dict[str, Any]:
  """Env config overrides from text: ``"obs_noise=0.01,home_tcp=(0.3,0,0.25)"`` or a list of
  ``NAME=VALUE`` items. Values are Python literals (numbers, booleans, tuples); anything else
  is kept as a string. Names are checked by :func:`make` / :func:`config_with`."""
  items = split_options(options) if isinstance(options, str) else list(options)
  out: dict[str, Any] = {}
  for item in items:
    name, sep, value = item.partition("=")
    if not sep or not name.strip().isidentifier():
      raise ValueError(f"env option {item!r} must look like NAME=VALUE")
    try:
      out[name.strip()] = ast.literal_eval(value.strip())
    except (ValueError, SyntaxError):
      out[name.strip()] = value.strip()
  return out


def make(name: str, **overrides):
  """Builds env ``name`` with config fields replaced by ``overrides``.

  Raises:
    ValueError: unknown name (lists the registered ones) or unknown / invalid override
      (lists the allowed fields, or says what values are allowed).
  """
  module = _module(name)
  return getattr(module, _REGISTRY[name][1])(module.default_config(), **overrides)


__all__ = [
  "make",
  "registered",
  "default_config",
  "config_with",
  "parse_options",
  "VOCAB",
  "INSTRUCTION_LENGTH",
  "tokenize",
  "detokenize",
]
