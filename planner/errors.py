"""The planner's exceptions: every one is a ``ValueError`` so callers may catch that alone."""

from __future__ import annotations


class PlannerError(ValueError):
    """Base class of everything the planner raises on bad input or an impossible request."""


class InvalidParameterError(PlannerError):
    """A :class:`~planner.params.PlannerParams` field is out of range or unknown."""


class InvalidInputError(PlannerError):
    """An argument of a planning call is malformed (unknown edge, negative rate, bad shape)."""


class NoRouteError(PlannerError):
    """No simple, connection-valid route joins the origin edge to the destination edge."""
