"""The errors the commands report, in a module of their own: every reader of a format (polgs/dataset.py and
the foreign layouts in polgs/interop/, which the dataset writer uses for cameras.npz) raises the same
DatasetError without importing each other, and polgs/cli.py names every error it turns into one line
without importing the trainer or Dr.Jit (a command that stops at its arguments starts in a fraction of a
second). `polgs.dataset.DatasetError`, `polgs.fit.TrainingError` and `polgs.backend.BackendError` are
these classes."""


class DatasetError(ValueError):
    """A dataset on disk is missing, malformed or inconsistent; the message says what and where."""


class TrainingError(RuntimeError):
    """Training cannot go on (NaN loss, empty model); the message names the iteration."""


class TrainingInterrupted(TrainingError):
    """Ctrl-C / SIGTERM: the checkpoint was written; the message says how to resume."""


class BackendError(RuntimeError):
    """Raised when the requested Dr.Jit backend cannot run on this machine."""
