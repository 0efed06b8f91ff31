"""The evaluation's user-input error (rooted in :class:`priorkit.errors.PriorkitError`)."""

from __future__ import annotations

from priorkit.errors import PriorkitError


class EvalError(PriorkitError):
    """A predictions file, or the shards it is scored against, cannot be evaluated as given."""
