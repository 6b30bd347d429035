"""Errors the core raises: each says what was wrong, where, and what to do about it."""


class FleetError(ValueError):
    """The fleet cannot be scored as given (bad shapes, empty demonstrators, too few of them)."""


class NotIdentifiableError(RuntimeError):
    """Every EM restart collapsed: the fleet shows no expertise differences to learn from."""
