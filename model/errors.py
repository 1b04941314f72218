"""Errors of the model package: one typed shape error that callers (the CLI) can show in one line."""
from __future__ import annotations


class ShapeError(ValueError):
    """A tensor given to the model or one of its heads has the wrong shape; the message names it and the fix."""
