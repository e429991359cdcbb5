"""The errors a training run reports as one ``error:`` line (``python -m cfjax.train``).

They live apart from :mod:`cfjax.train` so that the CLI, run as ``__main__``, catches the same
classes the pipeline raises (a class defined in the ``__main__`` module is a different class
from the one ``import cfjax.train`` makes).
"""


class NonFiniteLossError(RuntimeError):
  """A loss went NaN/inf; the run stops and the last good checkpoint stays."""


class RunFolderError(ValueError):
  """The run folder does not fit the request (exists without --resume, missing for --resume)."""


class RunConfigError(ValueError):
  """A value of the run's configuration cannot be used (an unknown env, a missing demos file, a
  flag that conflicts with the run being resumed)."""


class RunLockedError(RuntimeError):
  """Another live process holds the run folder."""


class WriteError(RuntimeError):
  """A file of the run could not be written (a full disk, a quota, permissions, a read-only
  file system); the message names the path and what to free. Everything already written
  stays, and the half-written file is removed."""
