"""Errors of the visualization core."""
from __future__ import annotations


class VizError(ValueError):
    """A visualization setting is malformed (the message names it)."""
