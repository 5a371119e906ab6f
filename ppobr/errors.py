"""Errors that mean "training cannot go on", shown by the CLI as one line (exit status 2)."""


class TrainingDivergedError(RuntimeError):
    """A loss, an observation or a reward became NaN/inf; training stopped and the last good
    checkpoint is kept."""


class UnsupportedSpaceError(ValueError):
    """An observation or action space (or key) the trainer has no encoder or distribution for."""
