"""Chunk geometry, overlap-blend weights, blending and executors (DESIGN.md §1).

Indices are 0-based. Chunk k is requested at control time ``t_k = k*S`` and covers
``[t_k, t_k + L)``. Zones of a chunk: frozen ``[0, d)``, editable ``[d, O)``, future ``[O, L)``.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class ChunkSpec:
  """Validated chunk geometry; frozen and hashable, so it can be a static jit argument.

  Attributes:
    L: chunk length (>= 1).
    O: overlap between consecutive chunks, ``0 <= O < L``.
    d: inference delay in control steps, ``0 <= d <= min(S, O)``.
  """

  L: int
  O: int
  d: int = 0

  def __post_init__(self):
    for name in ("L", "O", "d"):
      value = getattr(self, name)
      if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"ChunkSpec.{name} must be an int, got {value!r}")
    if self.L < 1:
      raise ValueError(f"ChunkSpec.L must be >= 1, got L={self.L}")
    if not 0 <= self.O < self.L:
      raise ValueError(
          f"ChunkSpec.O must satisfy 0 <= O < L={self.L}, got O={self.O}")
    if not 0 <= self.d <= min(self.S, self.O):
      raise ValueError(
          f"ChunkSpec.d must satisfy 0 <= d <= min(S={self.S}, O={self.O}), got d={self.d}")

  @property
  def S(self) -> int:  # pylint: disable=invalid-name
    """Stride: control steps each chunk commits, ``L - O``."""
    return self.L - self.O
