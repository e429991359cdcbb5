"""Stopping a run cleanly on SIGTERM (a cluster's preemption) or SIGINT (Ctrl-C).

While a run holds its folder (:func:`handled`), the first signal is only recorded: the
training stages look at :func:`requested` after each update call (BC) or iteration (AWAC),
save a checkpoint of where they are and raise :class:`RunInterrupted`, which the CLI reports
as one line naming what was saved and how to resume (exit code :data:`EXIT_CODE`). Outside the
training loops (demonstrations, evaluation, the report) there is nothing in flight worth
keeping, so the stage in progress stops at once with the same error; every file it writes is
atomic, so nothing half-made stays. A second signal stops the process at once
(``KeyboardInterrupt``).
"""

from __future__ import annotations

import contextlib
import signal
import threading

# sysexits.h EX_TEMPFAIL: a temporary failure, the caller is invited to retry (--resume).
EXIT_CODE = 75
SIGNALS = (signal.SIGTERM, signal.SIGINT)


class RunInterrupted(RuntimeError):
  """The run stopped on a signal after saving what it had (the message says what).

  Attributes:
    signal_name: ``"SIGTERM"`` or ``"SIGINT"``.
  """

  def __init__(self, message: str, signal_name: str):
    super().__init__(message)
    self.signal_name = signal_name


class _State:
  def __init__(self):
    self.signal_name: str | None = None
    self.deferred = False  # inside a training loop: record the signal, stop at the next save


_STATE = _State()


def requested() -> str | None:
  """The name of the signal received since :func:`handled` began, or None."""
  return _STATE.signal_name


def _handler(signum, frame):  # pylint: disable=unused-argument
  name = signal.Signals(signum).name
  if _STATE.signal_name is not None:  # the second signal: stop now
    raise KeyboardInterrupt(f"second {name}")
  _STATE.signal_name = name
  if not _STATE.deferred:
    raise RunInterrupted(
      "the stage in progress (demonstrations, an evaluation or the report) is redone on "
      "--resume; every checkpoint written stays",
      name,
    )


@contextlib.contextmanager
def handled():
  """Installs the handlers for the block (in the main thread only; elsewhere a no-op) and
  restores the previous ones after it."""
  if threading.current_thread() is not threading.main_thread():
    yield
    return
  previous = {s: signal.signal(s, _handler) for s in SIGNALS}
  _STATE.signal_name, _STATE.deferred = None, False
  try:
    yield
  finally:
    for s, old in previous.items():
      signal.signal(s, old)
    _STATE.signal_name, _STATE.deferred = None, False


@contextlib.contextmanager
def deferred():
  """Inside a training loop: a signal is recorded, not raised; the loop checks
  :func:`requested` after each update call and stops there after saving."""
  before = _STATE.deferred
  _STATE.deferred = True
  try:
    yield
  finally:
    _STATE.deferred = before
