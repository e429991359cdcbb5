"""What a :class:`cfjax.config.TrainConfig` field carries besides its default: the flag's help,
its allowed range, its resume policy and the paper's value (docs/design.md §9's table).

A field is declared with :func:`flag_field`; a float or int field without a range is refused
when the config class is defined (:func:`check_fields`), so adding a flag is one line and
forgetting its range is an import error, not a ``KeyError`` at the first run.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from typing import Any

# Resume policies (``--resume`` compares the given flags with the stored run):
FIXED = "fixed"  # what is trained: must equal the stored value
MAY_CHANGE = "may_change"  # what is evaluated, logged or how it runs: the new value is stored
LOCATION = "location"  # locates or starts the run (--out, --resume): not compared
RESUME_POLICIES = (FIXED, MAY_CHANGE, LOCATION)


@dataclasses.dataclass(frozen=True)
class Range:
  """An interval of allowed values; None = unbounded on that side.

  Attributes:
    low, high: the bounds.
    low_open, high_open: whether each bound is excluded.
  """

  low: float | None = None
  high: float | None = None
  low_open: bool = False
  high_open: bool = False

  def contains(self, value: float) -> bool:
    low, high = self.low, self.high
    return (low is None or (value > low if self.low_open else value >= low)) and (
      high is None or (value < high if self.high_open else value <= high)
    )

  def text(self, what: str = "a finite number") -> str:
    """``"a finite number in (0, 1]"``, ``"an int >= 1"``, ...: what the value must be."""
    if self.low is None and self.high is None:
      return what
    if self.high is None:
      return f"{what} {'>' if self.low_open else '>='} {_num(self.low)}"
    if self.low is None:
      return f"{what} {'<' if self.high_open else '<='} {_num(self.high)}"
    return (
      f"{what} in {'(' if self.low_open else '['}{_num(self.low)}, {_num(self.high)}"
      f"{')' if self.high_open else ']'}"
    )


def _num(value: float) -> str:
  return str(int(value)) if float(value).is_integer() else str(value)


ANY = Range()
NON_NEGATIVE = Range(0)
POSITIVE = Range(0, low_open=True)
AT_LEAST_ONE = Range(1)
UNIT = Range(0, 1)  # [0, 1]


def flag_field(
  help: str,  # pylint: disable=redefined-builtin
  default: Any,
  *,
  range: Range | None = None,  # pylint: disable=redefined-builtin
  resume: str = FIXED,
  choices: tuple[str, ...] | None = None,
  paper: str = "",
  note: str = "",
  hint: str = "",
  since: str = "",
  before: Any = None,
):
  """A ``dataclasses.field`` of a config flag.

  Args:
    help: the flag's help text (``python -m cfjax.train --help``).
    default: cfjax's default.
    range: allowed values of a float or int flag (required for those).
    resume: one of :data:`RESUME_POLICIES`.
    choices: the allowed values of a string flag with a fixed set.
    paper: what the paper states for it (docs/design.md §9; ``"not stated"`` where it gives
      none, empty for sizes and bookkeeping).
    note: why cfjax's default departs from the paper or the component (the same table).
    hint: appended to the out-of-range message (e.g. ``"0 = all"``).
    since: for a flag added after runs were made, what added it. A stored config without the
      field (:func:`check_stored`) then reads as ``before`` (:func:`with_older_values`);
      empty: every stored config must name the field.
    before: with ``since``, what the runs made before the flag did (None: its default).
  """
  if resume not in RESUME_POLICIES:
    raise ValueError(f"resume must be one of {RESUME_POLICIES}, got {resume!r}")
  if range is not None and not isinstance(range, Range):
    raise ValueError(f"range must be a cfjax.flags.Range, got {range!r}")
  if choices is not None:
    choices = tuple(choices)
    if default not in choices:
      raise ValueError(f"default {default!r} is not one of its choices {choices}")
  metadata = dict(
    help=help,
    range=range,
    choices=choices,
    resume=resume,
    paper=paper,
    note=note,
    hint=hint,
    since=since,
    before=default if before is None else before,
  )
  if before is not None and not since:
    raise ValueError("before= describes runs made before the flag: it needs since=")
  return dataclasses.field(default=default, metadata=metadata)


def _type_name(field: dataclasses.Field) -> str:
  """``"float"``, ``"int"``, ``"bool"``, ``"str"``, ...: the field's annotation by name."""
  return field.type if isinstance(field.type, str) else getattr(field.type, "__name__", "")


def _numeric_kind(field: dataclasses.Field) -> str | None:
  kind = _type_name(field)
  return kind if kind in ("float", "int") else None


def check_fields(cls: type) -> type:
  """Class decorator: every field was made by :func:`flag_field`, and every float or int
  field has a range (raises ``TypeError`` naming the field otherwise)."""
  for field in dataclasses.fields(cls):
    if "resume" not in field.metadata:
      raise TypeError(f"{cls.__name__}.{field.name} must be declared with cfjax.flags.flag_field")
    if _numeric_kind(field) and field.metadata["range"] is None:
      raise TypeError(f"{cls.__name__}.{field.name} is a {field.type} flag without a range")
  return cls


def check_ranges(config: Any) -> None:
  """Every float flag of ``config`` is a finite number and every int flag an int, inside its
  field's range, and every flag with choices one of them; otherwise ``ValueError`` naming the
  flag, what is allowed and the value."""
  for field in dataclasses.fields(config):
    value, choices = getattr(config, field.name), field.metadata["choices"]
    if choices is not None and value not in choices:
      raise ValueError(f"{flag_name(field.name)} must be one of {choices}, got {value!r}")
    kind = _numeric_kind(field)
    if kind is None:
      continue
    allowed = field.metadata["range"]
    if kind == "float":
      ok = isinstance(value, (int, float)) and not isinstance(value, bool)
      ok = ok and math.isfinite(value) and allowed.contains(value)
      what = "a finite number"
    else:
      ok = isinstance(value, int) and not isinstance(value, bool) and allowed.contains(value)
      what = "an int"
    if not ok:
      hint = field.metadata["hint"]
      raise ValueError(
        f"{flag_name(field.name)} must be {allowed.text(what)}"
        f"{f' ({hint})' if hint else ''}, got {value!r}"
      )


_JSON_TYPES = {"bool": "true or false", "int": "an integer", "float": "a number", "str": "a string"}


def check_stored(cls: type, values: dict[str, Any]) -> None:
  """A stored config (a run's config.json) checked field by field against ``cls``: every
  field present (but those with a ``since``, added after older runs), no unknown key, and each
  value of its field's JSON type (booleans strictly
  ``true``/``false``, an int field an integer, a float field a number, a string a string).
  ``ValueError`` naming the fields otherwise; ranges are :func:`check_ranges`' (the config's
  own validation)."""
  fields = {f.name: f for f in dataclasses.fields(cls)}
  # A field added after the run was made reads as its default (flag_field's ``since``).
  missing = sorted(n for n in set(fields) - set(values) if not fields[n].metadata.get("since"))
  unknown = sorted(set(values) - set(fields))
  if missing or unknown:
    parts = ([f"missing {missing}"] if missing else []) + (
      [f"unknown {unknown}"] if unknown else []
    )
    raise ValueError(f"its fields do not match this cfjax's: {'; '.join(parts)}")
  for name, value in values.items():
    kind = _type_name(fields[name])
    ok = {
      "bool": isinstance(value, bool),
      "int": isinstance(value, int) and not isinstance(value, bool),
      "float": isinstance(value, (int, float)) and not isinstance(value, bool),
      "str": isinstance(value, str),
    }.get(kind, True)
    if not ok:
      raise ValueError(f'"{name}" must be {_JSON_TYPES[kind]}, got {value!r}')


def with_older_values(cls: type, values: dict[str, Any]) -> dict[str, Any]:
  """``values`` (a stored config that passed :func:`check_stored`) with each field added after
  it was written (``since``) set to what runs made before that field did (``before``)."""
  added = {
    f.name: f.metadata["before"]
    for f in dataclasses.fields(cls)
    if f.metadata.get("since") and f.name not in values
  }
  return {**values, **added}


def names_with(cls: type, resume: str) -> tuple[str, ...]:
  """The fields of ``cls`` whose resume policy is ``resume``, in declaration order."""
  return tuple(f.name for f in dataclasses.fields(cls) if f.metadata["resume"] == resume)


def flag_name(name: str) -> str:
  """The CLI flag of field ``name``: ``--name-with-dashes``."""
  return "--" + name.replace("_", "-")


def as_flags(overrides: dict[str, Any]) -> list[str]:
  """Field overrides as command-line flags: ``{"lambda_b": 0.1, "normalize": False}`` ->
  ``["--lambda-b=0.1", "--normalize=false"]`` (for a run started as a process)."""
  return [
    f"{flag_name(name)}={str(value).lower() if isinstance(value, bool) else value}"
    for name, value in overrides.items()
  ]


def parse_bool(text: str) -> bool:
  """A boolean flag value: 1/true/yes/on or 0/false/no/off (any case)."""
  low = text.lower()
  if low in ("1", "true", "yes", "on"):
    return True
  if low in ("0", "false", "no", "off"):
    return False
  raise argparse.ArgumentTypeError(f"expected a boolean (true/false), got {text!r}")
