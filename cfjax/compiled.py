"""One small LRU cache for functions that are expensive to compile (jitted rollouts, env steps).

``jax.jit`` caches compilations per function object, so code that *builds* jitted functions on
demand (:func:`cfjax.rollouts.rollout`, :func:`cfjax.env_steps.batched_env`, the demo rollouts
of :mod:`cfjax.data`, the reset-key splitter of :mod:`cfjax.distributed`) keeps what it built in
a :class:`Cache`, keyed by the :func:`token` of each static argument: hashable objects by value,
unhashable ones by identity. An entry keeps its arguments alive while it lives, so an identity
token is never reused by another object under it. Each cache is bounded (least recently used
entries go first); :func:`clear` empties every cache of the process.
"""

from __future__ import annotations

import collections
import functools
from typing import Any, Callable, Hashable, Sequence, TypeVar
import weakref

T = TypeVar("T")

_CACHES: "weakref.WeakSet[Cache]" = weakref.WeakSet()
_KWARGS = object()  # separates positional from keyword arguments in a key


def token(obj) -> tuple:
  """Cache-key part of ``obj``: ``("h", obj)`` when hashable, else ``("id", id(obj))``."""
  try:
    hash(obj)
    return ("h", obj)
  except TypeError:
    return ("id", id(obj))


class Cache:
  """A bounded LRU map from static arguments to what was built from them.

  Args:
    name: what the cache holds (for ``repr``).
    maxsize: entries kept, >= 1.
  """

  def __init__(self, name: str, maxsize: int):
    if isinstance(maxsize, bool) or not isinstance(maxsize, int) or maxsize < 1:
      raise ValueError(f"maxsize must be an int >= 1, got {maxsize!r}")
    self.name = name
    self.maxsize = maxsize
    self._entries: collections.OrderedDict[Hashable, tuple[tuple, Any]] = collections.OrderedDict()
    _CACHES.add(self)

  def get(self, parts: Sequence[Any], make: Callable[[], T]) -> T:
    """The value cached for ``parts`` (keyed by their tokens), built by ``make()`` if missing."""
    key = tuple(token(p) for p in parts)
    entry = self._entries.get(key)
    if entry is None:
      entry = self._entries[key] = (tuple(parts), make())
      while len(self._entries) > self.maxsize:
        self._entries.popitem(last=False)
    else:
      self._entries.move_to_end(key)
    return entry[1]

  def values(self) -> list:
    """The cached values, least recently used first."""
    return [value for _, value in self._entries.values()]

  def clear(self) -> None:
    self._entries.clear()

  def __len__(self) -> int:
    return len(self._entries)

  def __repr__(self) -> str:
    return f"Cache({self.name!r}, {len(self)}/{self.maxsize})"


def cached(maxsize: int) -> Callable[[Callable[..., T]], Callable[..., T]]:
  """Decorator: memoizes a factory on the tokens of its arguments in a :class:`Cache`.

  The wrapped function's cache is its ``cache`` attribute.
  """

  def wrap(fn: Callable[..., T]) -> Callable[..., T]:
    cache = Cache(getattr(fn, "__qualname__", repr(fn)), maxsize)

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
      parts = args
      if kwargs:
        parts = args + (_KWARGS,) + tuple(x for item in sorted(kwargs.items()) for x in item)
      return cache.get(parts, lambda: fn(*args, **kwargs))

    wrapper.cache = cache
    return wrapper

  return wrap


def clear() -> None:
  """Empties every :class:`Cache` of the process."""
  for cache in list(_CACHES):
    cache.clear()


__all__ = ["Cache", "cached", "clear", "token"]
