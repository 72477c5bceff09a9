"""Errors of a run that the CLI reports in one line (importable without loading the physics)."""


class InstabilityError(RuntimeError):
    """The physics diverged (NaN or huge accelerations): the run cannot go on."""
