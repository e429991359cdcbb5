"""The import graph of cfjax, envs and experiments: no cycles, and arrows point down only
(docs/architecture.md: envs -> cfjax core -> data -> stages -> config -> pipeline ->
train/experiments).

Every import counts, also one inside a function (a lazy import is still a dependency).
"""

from __future__ import annotations

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("cfjax", "envs", "experiments")


def _modules() -> dict[str, pathlib.Path]:
  found = {}
  for package in PACKAGES:
    for path in sorted((ROOT / package).rglob("*.py")):
      parts = list(path.relative_to(ROOT).with_suffix("").parts)
      if parts[-1] == "__init__":
        parts = parts[:-1]
      found[".".join(parts)] = path
  return found


def _is_package(path: pathlib.Path) -> bool:
  return path.name == "__init__.py"


def _imports(name: str, path: pathlib.Path, modules) -> set[str]:
  """The project modules ``name`` imports (``from a import b`` counts ``a.b`` where that is a
  module, else ``a``)."""
  package = name if _is_package(path) else name.rpartition(".")[0]
  out = set()
  for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
    if isinstance(node, ast.Import):
      out.update(a.name for a in node.names if a.name in modules)
    elif isinstance(node, ast.ImportFrom):
      base = node.module or ""
      if node.level:
        anchor = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
        base = f"{anchor}.{base}" if base else anchor
      for alias in node.names:
        if f"{base}.{alias.name}" in modules:
          out.add(f"{base}.{alias.name}")
        elif base in modules:
          out.add(base)
  out.discard(name)
  return out


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
  modules = _modules()
  return {name: _imports(name, path, modules) for name, path in modules.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
  found, state, stack = [], {}, []

  def visit(node):
    state[node] = "open"
    stack.append(node)
    for nxt in sorted(graph.get(node, ())):
      if state.get(nxt) == "open":
        found.append(stack[stack.index(nxt) :] + [nxt])
      elif nxt not in state:
        visit(nxt)
    stack.pop()
    state[node] = "done"

  for node in sorted(graph):
    if node not in state:
      visit(node)
  return found


def test_the_graph_is_read(graph):
  # The walk sees the known arrows (a broken walk would pass the tests below vacuously).
  assert "cfjax.config" in graph["cfjax.pipeline"]
  assert "cfjax.pipeline" in graph["cfjax.train"]  # lazy, inside train()
  assert "cfjax._platform" in graph["envs"]
  assert "experiments.common" in graph["experiments.seeds"]


def test_no_import_cycles(graph):
  assert _cycles(graph) == []


def test_cycle_finder_finds_a_cycle():
  assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c", "a"]]


def test_envs_use_only_the_platform_set_up_of_cfjax(graph):
  for name, deps in graph.items():
    if name.split(".")[0] == "envs":
      assert {d for d in deps if d.startswith("cfjax")} <= {"cfjax", "cfjax._platform"}, name


# Modules above the stages; nothing below them may import one.
TOP = {
  "cfjax.config",
  "cfjax.defaults_table",
  "cfjax.run_start",
  "cfjax.pipeline",
  "cfjax.finished_runs",
  "cfjax.train",
  "cfjax.report",
}


def test_arrows_point_down(graph):
  for name, deps in graph.items():
    if name.startswith("experiments") or name in TOP:
      continue
    assert not deps & TOP, f"{name} imports {sorted(deps & TOP)}"
    assert not any(d.startswith("experiments") for d in deps), name
  assert not graph["cfjax.config"] & {"cfjax.pipeline", "cfjax.train"}
  assert "cfjax.train" not in graph["cfjax.pipeline"]
