"""Gain search on the simulator (`softarm tune`): a space file (:mod:`.space`), a
score per trial (:mod:`.objective`), a pool that runs trials locally or on Ray
(:mod:`.execution`), the Optuna study that resumes (:mod:`.study`) and the report
folder (:mod:`.report`). Shipped spaces: ``console/tuning/spaces/<experiment>.toml``."""

from pathlib import Path

SPACES_DIR = Path(__file__).parent / "spaces"
"""The shipped space files, one per experiment they tune."""
