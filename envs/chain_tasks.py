"""The task algebra of arm_chain: its subtasks and their instructions, the expert's phases, a
symbolic state of the scene, and the chains of subtasks feasible from a start
(:mod:`envs.arm_chain` steps them in MuJoCo).
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np


NUM_SUBTASKS = 5
BLOCKS = ("red", "blue")
BLOCK_HALF = 0.02  # half edge of the cube blocks (arm_chain.xml)
KINDS = ("lift", "place", "stack", "open", "close", "press")
# (kind, block, other block); block indices into BLOCKS, -1 where unused.
TASKS: tuple[tuple[str, int, int], ...] = (
  ("lift", 0, -1),
  ("lift", 1, -1),
  ("place", 0, -1),
  ("place", 1, -1),
  ("stack", 0, 1),
  ("stack", 1, 0),
  ("open", -1, -1),
  ("close", -1, -1),
  ("press", -1, -1),
)
# Expert phases per kind (4 each) and their nominal lengths in control steps (x U[0.8, 1.2]).
PHASES = {
  "lift": ("approach", "descend", "grasp", "lift"),
  "place": ("carry", "lower", "release", "retreat"),
  "stack": ("carry", "lower", "release", "retreat"),
  "open": ("approach", "descend", "push", "retreat"),
  "close": ("approach", "descend", "push", "retreat"),
  "press": ("approach", "press", "hold", "rise"),
}
PHASE_STEPS = {
  "lift": (12.0, 6.0, 4.0, 6.0),
  "place": (14.0, 6.0, 4.0, 5.0),
  "stack": (14.0, 6.0, 4.0, 5.0),
  "open": (12.0, 7.0, 12.0, 5.0),
  "close": (12.0, 7.0, 12.0, 5.0),
  "press": (12.0, 6.0, 4.0, 5.0),
}


def instruction_text(task: int) -> str:
  kind, block, other = TASKS[task]
  if kind == "lift":
    return f"lift the {BLOCKS[block]} block"
  if kind == "place":
    return f"place the {BLOCKS[block]} block in the green zone"
  if kind == "stack":
    return f"stack the {BLOCKS[block]} block on the {BLOCKS[other]} block"
  if kind == "press":
    return "press the button"
  return f"{kind} the slider"


# ----------------------------------------------------------------------------- chains


@dataclasses.dataclass(frozen=True)
class Symbolic:
  """What a chain has made of the scene: the slider, the hand, the stack, the zone."""

  slider_open: bool
  holding: int = -1  # block in hand, -1 none
  on: tuple = (-1, -1)  # on[i]: the block that block i stands on, -1 the table
  in_zone: tuple = (False, False)


def feasible(s: Symbolic, task: int) -> bool:
  kind, x, y = TASKS[task]
  free_hand = s.holding == -1
  if kind == "lift":
    return free_hand and s.on[1 - x] != x
  if kind == "place":
    return s.holding == x and not s.in_zone[1 - x]
  if kind == "stack":
    return s.holding == x
  if kind == "open":
    return free_hand and not s.slider_open
  if kind == "close":
    return free_hand and s.slider_open
  return free_hand  # press


def apply(s: Symbolic, task: int) -> Symbolic:
  kind, x, y = TASKS[task]
  on, zone = list(s.on), list(s.in_zone)
  if kind == "lift":
    on[x], zone[x] = -1, False
    return dataclasses.replace(s, holding=x, on=tuple(on), in_zone=tuple(zone))
  if kind == "place":
    zone[x] = True
    return dataclasses.replace(s, holding=-1, in_zone=tuple(zone))
  if kind == "stack":
    on[x] = y
    return dataclasses.replace(s, holding=-1, on=tuple(on))
  if kind in ("open", "close"):
    return dataclasses.replace(s, slider_open=kind == "open")
  return s


def feasible_chains(slider_open: bool, length: int = NUM_SUBTASKS) -> np.ndarray:
  """Every chain of ``length`` distinct tasks feasible from blocks on the table and the
  slider ``slider_open`` (int32 [n, length], lexicographic)."""
  out = []
  for chain in itertools.permutations(range(len(TASKS)), length):
    s = Symbolic(slider_open=slider_open)
    for task in chain:
      if not feasible(s, task):
        break
      s = apply(s, task)
    else:
      out.append(chain)
  return np.asarray(out, np.int32)
