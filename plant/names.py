"""The names of softarm's plants: the one list, in the standard library only (``softarm --help``
lists them without loading numpy or Pinocchio; :mod:`plant.catalog` builds their models)."""

from __future__ import annotations

__all__ = ["PLANT_NAMES"]

PLANT_NAMES: tuple[str, ...] = ("grub", "king-louie", "baxter")
"""The 1-DoF inflatable joint, the 4-DoF inflatable arm of King Louie, the 7-DoF Baxter arm."""
