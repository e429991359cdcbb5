"""The Markdown results table: one row per executor, metric columns in the paper's order."""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence


# (key, header, +1 higher is better / -1 lower is better), in table order.
_COLUMNS = (
  ("success", "Success", +1),
  # A chained env's (CALVIN's) columns: average completed length, then at least k completed.
  ("avg_len", "Avg. Len", +1),
  *((f"len>={k}", f"≥{k}", +1) for k in range(1, 10)),
  ("msd1", "MSD-Δa", -1),
  ("msd2", "MSD-Δ²a", -1),
  ("msd3", "MSD-Δ³a", -1),
  ("bjump", "Bjump", -1),
  ("bratio", "Bratio", -1),
  ("bratio_step", "Bratio_step", -1),
  ("hf_ratio", "HF_ratio", -1),
  ("hf_ratio_delta", "HF_ratio_Δ", -1),
  ("tv_l1", "TV-L1", -1),
  ("seam_step", "Seam step", -1),
  ("seam_step_ratio", "Seam step ratio", -1),
  ("prediction_age", "Pred. age (steps)", -1),
  ("arl", "ARL (ms)", -1),
)
_ALIASES = {alias.lower(): key for key, header, _ in _COLUMNS for alias in (key, header)}
_ALIASES.update({"arl (ms)": "arl", "success_rate": "success"})
_SKIPPED = ("num_episodes", "num_valid_steps")


def header(key: str) -> str:
  """The column header of metric ``key`` (``msd2`` -> ``MSD-Δ²a``); the key itself if none."""
  return {k: h for k, h, _ in _COLUMNS}.get(key, key)


def _cell(value, spread, precision: int, scale: float) -> str:
  v = float(value)
  if math.isnan(v):
    return "n/a"
  text = f"{v * scale:.{precision}f}"
  if spread is not None and not math.isnan(float(spread)):
    text += f" ± {float(spread) * scale:.{precision}f}"
  return text


def to_markdown(
  table: Mapping[str, Mapping[str, Any]],
  spread: Mapping[str, Mapping[str, Any]] | None = None,
  precision: int = 3,
  bold_best: bool = False,
  columns: Sequence[str] | None = None,
  first: str = "Executor",
) -> str:
  """A markdown results table: one row per executor, metric columns in the paper's order.

  Columns (where present in any row): Success, Avg. Len and ≥k (a chained env), MSD-Δa,
  MSD-Δ²a, MSD-Δ³a, Bjump, Bratio, Bratio_step, HF_ratio, HF_ratio_Δ, TV-L1, ARL (ms); then any
  other keys as given. Metric keys
  may be :mod:`cfjax.metrics` keys (``msd1``, ...) or the headers; the counts ``num_episodes``
  and ``num_valid_steps`` of :func:`cfjax.metrics.compute` are skipped, so its output can be
  passed as a row. ``arl`` is in SECONDS (what :func:`cfjax.timing.arl` returns) and shown in
  milliseconds. NaN prints ``n/a``, a missing cell ``—``.

  Args:
    table: ``{row: {metric: value}}``.
    spread: optional ``{row: {metric: std or sem}}`` printed as ``mean ± spread``.
    precision: decimals.
    bold_best: bold the column best (highest Success, lowest otherwise; extra columns never).
    columns: the metric keys to show, in this order (those present in some row); default all.
    first: the header of the row-name column.

  Returns:
    The table as a string (no trailing newline).
  """
  if not table:
    raise ValueError("table must hold at least one row")
  rows = {}
  extra = []
  for row, metrics in table.items():
    rows[row] = {}
    for name, value in metrics.items():
      if name in _SKIPPED:
        continue
      key = _ALIASES.get(str(name).lower(), name)
      rows[row][key] = value
      if key not in _ALIASES.values() and key not in extra:
        extra.append(key)
  spreads = {}
  for row, metrics in (spread or {}).items():
    if row not in rows:
      raise ValueError(f"spread row {row!r} is not a table row; rows are {list(rows)}")
    spreads[row] = {_ALIASES.get(str(k).lower(), k): v for k, v in metrics.items()}
  present = {k for metrics in rows.values() for k in metrics}
  if columns is None:
    columns = [(k, h, s) for k, h, s in _COLUMNS if k in present] + [(k, str(k), 0) for k in extra]
  else:
    senses = {k: s for k, _, s in _COLUMNS}
    columns = [(k, header(k), senses.get(k, 0)) for k in columns if k in present]
  best = {}
  if bold_best:
    for key, _, sense in columns:
      vals = [float(m[key]) for m in rows.values() if key in m and not math.isnan(float(m[key]))]
      if sense and vals:
        best[key] = max(vals) if sense > 0 else min(vals)
  lines = [
    f"| {first} | " + " | ".join(h for _, h, _ in columns) + " |",
    "|---|" + "---:|" * len(columns),
  ]
  for row, metrics in rows.items():
    cells = []
    for key, _, _ in columns:
      if key not in metrics:
        cells.append("—")
        continue
      scale = 1000.0 if key == "arl" else 1.0
      text = _cell(metrics[key], spreads.get(row, {}).get(key), precision, scale)
      if key in best and float(metrics[key]) == best[key]:
        text = f"**{text}**"
      cells.append(text)
    lines.append(f"| {row} | " + " | ".join(cells) + " |")
  return "\n".join(lines)
