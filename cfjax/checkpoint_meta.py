"""What a cfjax checkpoint says about itself: its ``meta`` and ``layout`` JSON, and the checks
that a checkpoint fits a run (used by :mod:`cfjax.checkpoint`, which re-exports the public names).

* ``meta``: env, observation/action size, chunk geometry, p, network config and the full run
  config (:func:`make_meta`), plus the ``stage``, ``step`` and ``cfjax_version`` that
  :func:`stamp_meta` adds when saving. :func:`expect_from` picks the fields a restore must match
  (:data:`MATCH_FIELDS`).
* ``layout``: every state leaf's path, shape and dtype (:func:`state_layout`), checked against
  the restore target before any array is read.

:func:`check_match` compares both with a run and raises :class:`CheckpointMismatchError` with
one line per differing field or leaf.
"""

from __future__ import annotations

import os
import pathlib
from typing import Any, Iterable, Mapping, Sequence

import jax
import numpy as np

import cfjax
from cfjax.fileio import jsonable

__all__ = [
  "CheckpointMismatchError",
  "MATCH_FIELDS",
  "REQUIRED_META_FIELDS",
  "check_int",
  "check_match",
  "check_target_leaves",
  "expect_from",
  "make_meta",
  "stamp_meta",
  "state_layout",
]

# Fields every checkpoint's meta must carry (make_meta builds them).
REQUIRED_META_FIELDS = (
  "env",
  "observation_size",
  "action_size",
  "chunk",
  "history_length",
  "network",
  "run_config",
)
# Fields that must agree to resume training or to evaluate a checkpoint with a given setup.
MATCH_FIELDS = ("env", "observation_size", "action_size", "chunk", "history_length", "network")
# Fields save() writes itself.
_RESERVED_META_FIELDS = ("stage", "step", "cfjax_version")

_MAX_LISTED = 10


class CheckpointMismatchError(ValueError):
  """A checkpoint was written for another setup (meta fields or state shapes differ).

  Attributes:
    path: the step folder.
    differences: one human-readable line per differing field or leaf.
  """

  def __init__(self, path: os.PathLike | str, header: str, differences: Sequence[str]):
    self.path = pathlib.Path(path)
    self.differences = tuple(differences)
    super().__init__(f"{header}: " + "; ".join(self.differences))


# --------------------------------------------------------------------------------------------
# Meta.


def check_int(name: str, value: Any, minimum: int) -> int:
  """``value`` as an int; ``ValueError`` naming ``name`` unless it is an int >= ``minimum``."""
  if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
    raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
  return int(value)


def make_meta(
  *,
  env: str,
  observation_size: int,
  action_size: int,
  spec: Any,
  history_length: int,
  network: Mapping[str, Any],
  run_config: Mapping[str, Any],
  **extra: Any,
) -> dict:
  """Builds the meta dict :func:`save` requires (field names shared with ``expect``).

  Args:
    env: environment name (``envs.make`` name).
    observation_size: observation vector size.
    action_size: action size A.
    spec: the chunk geometry, a ``cfjax.chunking.ChunkSpec`` or a mapping with ``L``, ``O``, ``d``.
    history_length: p.
    network: the config that rebuilds the networks (JSON-able).
    run_config: the full run config (JSON-able).
    **extra: further JSON-able fields, stored as given.

  Returns:
    ``{"env", "observation_size", "action_size", "chunk": {"L", "O", "d"}, "history_length",
    "network", "run_config", **extra}`` in plain JSON types.
  """
  if not isinstance(env, str) or not env:
    raise ValueError(f"env must be a non-empty str, got {env!r}")
  if isinstance(spec, Mapping):
    missing = [k for k in ("L", "O", "d") if k not in spec]
    if missing:
      raise ValueError(f"spec mapping must have keys L, O, d; missing {missing} in {dict(spec)}")
    chunk = {k: check_int(f"spec.{k}", spec[k], 0) for k in ("L", "O", "d")}
  elif all(hasattr(spec, k) for k in ("L", "O", "d")):
    chunk = {k: check_int(f"spec.{k}", getattr(spec, k), 0) for k in ("L", "O", "d")}
  else:
    raise ValueError(f"spec must be a ChunkSpec or a mapping with L, O, d; got {spec!r}")
  for name, value in (("network", network), ("run_config", run_config)):
    if not isinstance(value, Mapping):
      raise ValueError(f"{name} must be a mapping (a JSON-able config), got {type(value).__name__}")
  clash = sorted(set(extra) & (set(REQUIRED_META_FIELDS) | set(_RESERVED_META_FIELDS)))
  if clash:
    raise ValueError(f"extra meta fields {clash} clash with fields make_meta/save set")
  meta = {
    "env": env,
    "observation_size": check_int("observation_size", observation_size, 1),
    "action_size": check_int("action_size", action_size, 1),
    "chunk": chunk,
    "history_length": check_int("history_length", history_length, 0),
    "network": network,
    "run_config": run_config,
    **extra,
  }
  return jsonable(meta, "meta")


def expect_from(meta: Mapping[str, Any], fields: Iterable[str] = MATCH_FIELDS) -> dict:
  """The ``expect`` dict for :func:`restore`: ``meta``'s values of ``fields``.

  Raises:
    ValueError: a field is not in ``meta``.
  """
  fields = tuple(fields)
  missing = [f for f in fields if f not in meta]
  if missing:
    raise ValueError(f"meta lacks fields {missing}; it has {sorted(meta)}")
  return {f: meta[f] for f in fields}


_ABSENT = object()


def _same(a: Any, b: Any) -> bool:
  """JSON-value equality where True != 1 (``==`` alone would call them equal)."""
  if isinstance(a, bool) or isinstance(b, bool):
    return type(a) is type(b) and a == b
  if isinstance(a, list) and isinstance(b, list):
    return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
  if isinstance(a, dict) and isinstance(b, dict):
    return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
  return a == b


def _diff(stored: Any, expected: Any, field: str, top: bool = False) -> list[str]:
  """Lines naming each field where ``stored`` and ``expected`` differ (dicts recursed)."""
  if isinstance(stored, dict) and isinstance(expected, dict):
    keys = list(expected) if top else sorted(set(stored) | set(expected))
    out = []
    for key in keys:
      name = f"{field}.{key}" if field else key
      out += _diff(stored.get(key, _ABSENT), expected.get(key, _ABSENT), name)
    return out
  if stored is _ABSENT:
    return [f"checkpoint has no {field}, this run is {field}={expected!r}"]
  if expected is _ABSENT:
    return [f"checkpoint was written for {field}={stored!r}, this run has no {field}"]
  if _same(stored, expected):
    return []
  return [f"checkpoint was written for {field}={stored!r}, this run is {field}={expected!r}"]


# --------------------------------------------------------------------------------------------
# State layout.


def _leaf_info(leaf: Any) -> tuple[tuple[int, ...], str, bool]:
  """(shape, dtype name, is_prng_key) of an array, scalar or ShapeDtypeStruct."""
  dtype = getattr(leaf, "dtype", None)
  if dtype is None:
    dtype = np.asarray(leaf).dtype
  shape = tuple(int(s) for s in getattr(leaf, "shape", np.shape(leaf)))
  is_key = bool(jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key))
  return shape, str(dtype), is_key


_ALLOWED_LEAVES = (jax.Array, np.ndarray, np.generic, bool, int, float)


def state_layout(state_pytree: Any) -> dict:
  """JSON layout of a state pytree: leaf path -> shape, dtype (refuses non-array leaves)."""
  leaves, treedef = jax.tree_util.tree_flatten_with_path(state_pytree)
  if not leaves:
    raise ValueError("state_pytree has no array leaves; nothing to checkpoint")
  out = []
  for path, leaf in leaves:
    name = jax.tree_util.keystr(path)
    if not isinstance(leaf, _ALLOWED_LEAVES):
      raise ValueError(
        f"state_pytree leaf {name} is a {type(leaf).__name__}; allowed leaves: jax/numpy "
        "arrays (PRNG keys included) and python int/float/bool. Checkpoints hold arrays "
        "only; rebuild functions and modules from the meta config"
      )
    shape, dtype, _ = _leaf_info(leaf)
    out.append({"path": name, "shape": list(shape), "dtype": dtype})
  return {"leaves": out, "treedef": str(treedef)}


def check_target_leaves(target: Any) -> None:
  for path, leaf in jax.tree_util.tree_flatten_with_path(target)[0]:
    if not isinstance(leaf, (*_ALLOWED_LEAVES, jax.ShapeDtypeStruct)):
      raise ValueError(
        f"target_pytree leaf {jax.tree_util.keystr(path)} is a {type(leaf).__name__}; "
        "allowed: jax/numpy arrays, jax.ShapeDtypeStruct, python int/float/bool"
      )


def _layout_differences(stored: Mapping[str, Any], target: Any) -> list[str]:
  """Lines naming each leaf where the stored layout and the target pytree disagree."""
  stored_leaves = {d["path"]: (tuple(d["shape"]), d["dtype"]) for d in stored["leaves"]}
  target_leaves = {}
  for path, leaf in jax.tree_util.tree_flatten_with_path(target)[0]:
    shape, dtype, _ = _leaf_info(leaf)
    target_leaves[jax.tree_util.keystr(path)] = (shape, dtype)
  lines = []
  for name, (shape, dtype) in stored_leaves.items():
    if name not in target_leaves:
      lines.append(f"leaf {name} ({dtype}{list(shape)}) is in the checkpoint but not in the target")
      continue
    t_shape, t_dtype = target_leaves[name]
    keyish = dtype.startswith("key<") or t_dtype.startswith("key<")
    if t_shape != shape or (keyish and t_dtype != dtype):
      lines.append(
        f"leaf {name}: checkpoint has shape {shape} ({dtype}), target has shape "
        f"{t_shape} ({t_dtype})"
      )
  for name, (shape, dtype) in target_leaves.items():
    if name not in stored_leaves:
      lines.append(f"leaf {name} ({dtype}{list(shape)}) is in the target but not in the checkpoint")
  if len(lines) > _MAX_LISTED:
    lines = lines[:_MAX_LISTED] + [f"... and {len(lines) - _MAX_LISTED} more"]
  return lines


def stamp_meta(meta: Any, *, stage: str, step: int) -> dict:
  """``meta`` as plain JSON with ``stage``, ``step`` and ``cfjax_version`` added (for saving).

  Raises:
    ValueError: ``meta`` is not a mapping, lacks :data:`REQUIRED_META_FIELDS`, or already holds
      a ``stage``/``step``/``cfjax_version`` that contradicts the one being saved.
  """
  if not isinstance(meta, Mapping):
    raise ValueError(f"meta must be a mapping, got {type(meta).__name__}")
  missing = [f for f in REQUIRED_META_FIELDS if f not in meta]
  if missing:
    raise ValueError(
      f"meta lacks required fields {missing} (required: {list(REQUIRED_META_FIELDS)}; build "
      "it with cfjax.checkpoint.make_meta)"
    )
  meta = jsonable(dict(meta), "meta")
  own = {"stage": stage, "step": step, "cfjax_version": cfjax.__version__}
  for key, value in own.items():
    if key in meta and meta[key] != value:
      raise ValueError(f"meta[{key!r}]={meta[key]!r} contradicts the saved {key}={value!r}")
  meta.update(own)
  return meta


def check_match(
  step_dir: os.PathLike | str,
  meta: Mapping[str, Any],
  layout: Mapping[str, Any],
  target_pytree: Any,
  expect: Mapping[str, Any] | None,
) -> None:
  """Checks a stored checkpoint's ``meta`` against ``expect`` and its ``layout`` against the
  target pytree.

  Raises:
    CheckpointMismatchError: naming each field (stored and expected values) or each leaf (both
      shapes) that differs; meta fields are checked first.
  """
  if expect:
    lines = _diff(meta, jsonable(dict(expect), "expect"), "", top=True)
    if lines:
      raise CheckpointMismatchError(
        step_dir, f"checkpoint {step_dir} does not match this run", lines
      )
  lines = _layout_differences(layout, target_pytree)
  if lines:
    raise CheckpointMismatchError(
      step_dir, f"checkpoint {step_dir} does not fit the target pytree", lines
    )
