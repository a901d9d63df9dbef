"""theta files: the adaptive parameters saved, loaded and checked (Sec 4.2.3).

The thesis settles theta on the arm without payload, saves it as
theta_{m=0} and starts later trials from it. A theta file is a small JSON
document next to the recordings::

    {"format": "softarm-theta/1", "plant": "king-louie", "saved_at": "...",
     "law": "mrac-mpc", "joints": [...], "regressor": [[...], ...],
     "theta": [[...], ...], "composite": {...}}

Loading checks that the file belongs to the same plant, the same adapted
joints and the same regressor layout, and says which differs.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

from controllers.adaptive import AdaptiveMPC, ThetaMismatchError

__all__ = ["THETA_FORMAT", "ThetaFileError", "save_theta", "load_theta", "read_theta_file"]

THETA_FORMAT = "softarm-theta/1"


class ThetaFileError(ValueError):
    """A theta file that cannot be read or does not fit the controller."""


def save_theta(path: Path, controller: AdaptiveMPC, plant_name: str) -> Path:
    """Write the controller's theta to ``path`` (a ``.json`` file); returns it."""
    doc = {"format": THETA_FORMAT, "plant": plant_name, "saved_at": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    doc.update(controller.theta_state())
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    tmp.replace(path)  # atomic: a reader never sees half a file
    return path


def read_theta_file(path: Path) -> dict[str, Any]:
    """The document of a theta file, checked for its format (not for a controller)."""
    try:
        doc = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ThetaFileError(f"no theta file {path}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ThetaFileError(f"{path}: not a theta file ({err})") from None
    if not isinstance(doc, dict) or doc.get("format") != THETA_FORMAT:
        raise ThetaFileError(f"{path}: not a theta file (expected format {THETA_FORMAT!r})")
    theta = doc.get("theta")
    if not isinstance(theta, list) or not all(isinstance(link, list) for link in theta):
        raise ThetaFileError(f"{path}: 'theta' must be a list of lists, one per link")
    for link in theta:
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in link):
            raise ThetaFileError(f"{path}: theta holds a value that is not a finite number")
    return doc


def load_theta(path: Path, controller: AdaptiveMPC, plant_name: str) -> dict[str, Any]:
    """Load a theta file into ``controller``; ThetaFileError if it belongs to
    another plant, other joints or another regressor (the controller is then
    left as it was)."""
    doc = read_theta_file(path)
    if doc.get("plant") != plant_name:
        raise ThetaFileError(f"{Path(path).name}: theta of plant {doc.get('plant')!r}, not {plant_name!r}")
    try:
        controller.load_theta_state(doc)
    except (ThetaMismatchError, KeyError, TypeError, ValueError) as err:
        raise ThetaFileError(f"{Path(path).name}: {err}") from None
    return doc
