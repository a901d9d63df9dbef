"""Unit conversions the plants and the goal scripts share, in the standard library only (a goal
script's ``payload=3lb`` is parsed without loading a model)."""

from __future__ import annotations

__all__ = ["LB_KG"]

LB_KG = 0.45359237
"""One pound, kg (exact, by definition): the thesis gives its payloads in pounds."""
