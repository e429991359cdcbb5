"""Tests of cfjax.compiled: the one LRU cache of compiled functions."""

import pytest

from cfjax import compiled


class Unhashable:
  __hash__ = None


def test_tokens_by_value_or_identity():
  assert compiled.token((1, "a")) == ("h", (1, "a"))
  obj = Unhashable()
  assert compiled.token(obj) == ("id", id(obj))
  assert compiled.token(Unhashable()) != compiled.token(obj)


def test_lru_eviction_and_hits():
  cache = compiled.Cache("test", maxsize=2)
  built = []

  def make(x):
    built.append(x)
    return x * 10

  assert cache.get((1,), lambda: make(1)) == 10
  assert cache.get((2,), lambda: make(2)) == 20
  assert cache.get((1,), lambda: make(1)) == 10  # hit; 1 becomes the most recent
  assert cache.get((3,), lambda: make(3)) == 30  # evicts 2, the least recently used
  assert cache.get((1,), lambda: make(1)) == 10
  assert cache.get((2,), lambda: make(2)) == 20  # rebuilt
  assert built == [1, 2, 3, 2]
  assert len(cache) == 2 and cache.values() == [10, 20]
  with pytest.raises(ValueError, match="maxsize"):
    compiled.Cache("bad", maxsize=0)


def test_unhashable_parts_are_kept_alive_and_keyed_by_identity():
  cache = compiled.Cache("test", maxsize=4)
  a, b = Unhashable(), Unhashable()
  first = cache.get((a, 1), object)
  assert cache.get((a, 1), object) is first
  assert cache.get((b, 1), object) is not first
  del a  # the entry holds its parts, so the id cannot be reused while it lives
  assert len(cache) == 2


def test_cached_decorator_and_clear():
  calls = []

  @compiled.cached(maxsize=4)
  def factory(x, y=0):
    calls.append((x, y))
    return object()

  assert factory(1) is factory(1)
  assert factory(1, y=2) is factory(1, y=2)
  assert factory(1, y=2) is not factory(1)
  assert calls == [(1, 0), (1, 2)]
  compiled.clear()  # empties every cache, this one included
  assert len(factory.cache) == 0
  factory(1)
  assert calls == [(1, 0), (1, 2), (1, 0)]
