"""Retention of live recordings: keep the newest N GB, or N days, and remove the rest.

King Louie records about 100 kB per second of run at the control rate (docs/operator-guide.md,
"Recordings"): a day of demos is gigabytes, and without a policy nothing ever deletes a
recording. A :class:`RetentionPolicy` says what to keep:

- ``max_bytes``: the newest recordings whose sizes add up to at most this many bytes (the
  recording being written counts, and is never removed); every older one goes;
- ``max_age_s``: recordings last modified more than this long ago go.

Either or both. Only the console's own live recordings are candidates: files directly in
the recordings folder whose name is a live recording's (``<YYYYmmdd-HHMMSS>-<plant>-
<controller>.rrd``, :data:`LIVE_NAME`); experiments, tuning studies, theta files and presets in
its subfolders, and a recording saved there under another name, are never touched. Neither
is any file the recorder still writes (``protected``).

:func:`plan_removals` is the policy itself, pure (a file list and a clock in, the files to
remove out); :func:`apply_retention` lists a folder, removes what the plan says and logs each
removal. The live recorder (:class:`console.recorder.RunRecorder`) applies its policy from its
writer thread when a new recording starts and every minute after.
"""

from __future__ import annotations

import logging
import math
import os
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

__all__ = ["LIVE_NAME", "RetentionPolicy", "RecordingFile", "plan_removals", "list_live_recordings",
           "apply_retention"]

logger = logging.getLogger(__name__)

LIVE_NAME = re.compile(r"\d{8}-\d{6}-[A-Za-z0-9._-]+\.rrd")
"""The name of a live recording (console.recorder.recording_file_name, with a ``-2`` ... suffix)."""
GB = 1e9


@dataclass(frozen=True)
class RetentionPolicy:
    """What to keep of the live recordings (None: no limit of that kind).

    Attributes:
        max_bytes: keep the newest recordings up to this many bytes in all.
        max_age_s: keep the recordings modified within this many seconds.
    """

    max_bytes: int | None = None
    max_age_s: float | None = None

    def __post_init__(self) -> None:
        if self.max_bytes is not None and not (isinstance(self.max_bytes, int) and self.max_bytes > 0):
            raise ValueError(f"max_bytes must be a positive number of bytes, got {self.max_bytes!r}")
        if self.max_age_s is not None and not (self.max_age_s > 0 and math.isfinite(self.max_age_s)):
            raise ValueError(f"max_age_s must be a positive number of seconds, got {self.max_age_s!r}")

    @classmethod
    def from_options(cls, keep_gb: float | None = None, keep_days: float | None = None) -> RetentionPolicy | None:
        """The policy of ``--keep-recordings-gb`` and ``--keep-recordings-days`` (None for both:
        keep everything)."""
        if keep_gb is None and keep_days is None:
            return None
        for name, value in (("keep_gb", keep_gb), ("keep_days", keep_days)):
            if value is not None and not (value > 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        return cls(max_bytes=int(keep_gb * GB) if keep_gb is not None else None,
                   max_age_s=keep_days * 86400.0 if keep_days is not None else None)

    def describe(self) -> str:
        """The policy in words, e.g. ``"the newest 10 GB, at most 7 days old"``."""
        parts = []
        if self.max_bytes is not None:
            parts.append(f"the newest {self.max_bytes / GB:g} GB")
        if self.max_age_s is not None:
            parts.append(f"at most {self.max_age_s / 86400.0:g} days old")
        return ", ".join(parts) or "everything"


@dataclass(frozen=True)
class RecordingFile:
    """A recording as retention sees it: its name, size and modification time (s since the epoch)."""

    name: str
    size_bytes: int
    mtime_s: float


def plan_removals(files: Iterable[RecordingFile], policy: RetentionPolicy, now_s: float,
                  protected: Iterable[str] = (), busy_s: float = 0.0) -> list[RecordingFile]:
    """The recordings ``policy`` removes from ``files`` at wall time ``now_s``, oldest first.

    Newest first (by modification time, then name), each file is kept while the sizes so far,
    its own included, stay within ``max_bytes`` and it is no older than ``max_age_s``; once a
    file breaks the size budget, it and every older one go. ``protected`` files (the one being
    written) and files modified less than ``busy_s`` ago (another console writing into the same
    folder) are never removed, but their sizes count against the budget."""
    files = list(files)
    keep = set(protected) | {f.name for f in files if now_s - f.mtime_s < busy_s}
    newest_first = sorted(files, key=lambda f: (f.mtime_s, f.name), reverse=True)
    removed: list[RecordingFile] = []
    total = 0
    over = False
    for f in newest_first:
        total += f.size_bytes
        if f.name in keep:
            continue
        over = over or (policy.max_bytes is not None and total > policy.max_bytes)
        too_old = policy.max_age_s is not None and now_s - f.mtime_s > policy.max_age_s
        if over or too_old:
            removed.append(f)
    return removed[::-1]


def list_live_recordings(directory: Path) -> list[RecordingFile]:
    """The live recordings directly in ``directory`` (:data:`LIVE_NAME`; no links, no subfolders)."""
    out = []
    try:
        entries = list(os.scandir(directory))
    except FileNotFoundError:
        return []
    for entry in entries:
        if not LIVE_NAME.fullmatch(entry.name) or not entry.is_file(follow_symlinks=False):
            continue
        try:
            st = entry.stat(follow_symlinks=False)
        except FileNotFoundError:
            continue
        out.append(RecordingFile(entry.name, st.st_size, st.st_mtime))
    return out


def apply_retention(directory: Path, policy: RetentionPolicy, now_s: float, protected: Iterable[str] = (),
                    busy_s: float = 0.0, remove: Callable[[Path], None] = os.unlink) -> list[RecordingFile]:
    """Remove from ``directory`` what :func:`plan_removals` says, logging each one; returns the
    files removed. A file that cannot be removed (gone meanwhile, no permission) is logged and
    skipped."""
    directory = Path(directory)
    removed = []
    for f in plan_removals(list_live_recordings(directory), policy, now_s, protected, busy_s):
        try:
            remove(directory / f.name)
        except OSError as err:
            logger.warning("retention: could not remove %s: %s", directory / f.name, err)
            continue
        age_days = (now_s - f.mtime_s) / 86400.0
        logger.info("retention: removed %s (%.1f MB, %.1f days old) to keep %s", directory / f.name,
                    f.size_bytes / 1e6, age_days, policy.describe())
        removed.append(f)
    return removed
