"""Named presets: a plant's control mode and gains, saved as TOML and loaded back.

A preset is ``<folder>/<name>.toml`` (folder: ``recordings/presets`` by default,
:data:`DEFAULT_PRESETS_DIR`; names are plain names, :mod:`console.safe_names`)::

    # softarm preset (console.presets)
    format = 1
    plant = "king-louie"
    controller = "mrac-mpc"
    law = "mrac-mpc"                  # adaptive modes only: the law that ran
    saved_at = "2026-12-15T16:50:00+00:00"

    [weights]                         # MPC weights, one value per joint (controllers.gains)
    alpha = [10.0, 10.0, 10.0, 10.0]
    ...

    [adaptive_gains]                  # adaptive modes only (controllers.adaptive.AdaptiveGains)
    alpha_ref = [2.0, 2.0, 2.0, 2.0]
    gamma = [[300.0, 300.0], ...]     # one list per adapted link, one value per regressor element
    ...

:func:`save_preset` writes what runs now; :func:`load_preset` checks a file against
the running plant with the same schemas that check ``PATCH /api/gains`` and ``PATCH
/api/adaptive/gains`` (:func:`console.control.patch_weights`,
:func:`console.control.patch_adaptive_gains`), all of it before anything changes, so
a preset of another plant, a missing or extra gain, a NaN or a negative weight is
refused (:class:`PresetError`, a ValueError: the API's 422) with the runtime untouched.
:func:`reset_gains` puts the weights and the adaptive gains back to the controller's
defaults. The files are small hand-editable TOML; Python 3.11 reads them with
:mod:`tomllib`, and :func:`to_toml` writes them (floats as ``repr``, which reads back
to the same float).
"""

from __future__ import annotations

import datetime as dt
import math
import os
import tempfile
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from controllers.adaptive import ADAPTIVE_LAWS, AdaptiveGains
from controllers.gains import MPCWeights

from console.control import (
    ADAPTIVE_MODES,
    AdaptiveInactiveError,
    adaptive_gains_dict,
    patch_adaptive_gains,
    patch_weights,
    weights_dict,
)
from console.runtime import Runtime
from console.safe_names import safe_path, safe_stem

__all__ = [
    "DEFAULT_PRESETS_DIR",
    "FORMAT_VERSION",
    "Preset",
    "PresetError",
    "PresetNotFoundError",
    "PresetStore",
    "to_toml",
    "capture_preset",
    "save_preset",
    "load_preset",
    "apply_preset",
    "reset_gains",
]

DEFAULT_PRESETS_DIR = Path("recordings") / "presets"
"""Where presets are saved by default (relative to the working directory, beside theta files)."""
FORMAT_VERSION = 1
"""The ``format`` key of the files this module writes and reads."""
SUFFIX = ".toml"
_KEYS = ("format", "plant", "controller", "law", "saved_at", "weights", "adaptive_gains")


class PresetError(ValueError):
    """A preset that cannot be read, or does not fit the running plant; nothing was changed."""


class PresetNotFoundError(LookupError):
    """No saved preset of that name."""


@dataclass(frozen=True)
class Preset:
    """A preset as read from (or written to) its file.

    Attributes:
        name: the file's name without ``.toml``.
        plant: the plant it was saved on.
        controller: the control mode.
        weights: gain name -> one value per joint.
        law: the adaptive law (adaptive modes only).
        adaptive_gains: the :class:`AdaptiveGains` fields (adaptive modes only).
        saved_at: when it was saved (ISO 8601), if known.
    """

    name: str
    plant: str
    controller: str
    weights: dict[str, list[float]]
    law: str | None = None
    adaptive_gains: dict[str, Any] | None = None
    saved_at: str | None = None

    def summary(self) -> dict[str, Any]:
        """What GET /api/presets lists of it."""
        return {"name": self.name, "plant": self.plant, "controller": self.controller, "law": self.law,
                "saved_at": self.saved_at}


# -- TOML ------------------------------------------------------------------------------


def _toml_string(text: str) -> str:
    out = []
    for ch in text:
        code = ord(ch)
        if ch in ('"', "\\"):
            out.append("\\" + ch)
        elif 0x20 <= code < 0x7F:
            out.append(ch)
        else:
            out.append(f"\\u{code:04X}" if code <= 0xFFFF else f"\\U{code:08X}")
    return '"' + "".join(out) + '"'


def _toml_value(value: Any) -> str:
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"a preset holds finite numbers only, got {value}")
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to a preset")


def to_toml(preset: Preset) -> str:
    """The file text of ``preset`` (see the module docstring); reads back with :mod:`tomllib`."""
    lines = ["# softarm preset (console.presets): POST /api/presets/<name>/load, or viser's Presets folder",
             f"format = {FORMAT_VERSION}",
             f"plant = {_toml_string(preset.plant)}",
             f"controller = {_toml_string(preset.controller)}"]
    if preset.law is not None:
        lines.append(f"law = {_toml_string(preset.law)}")
    if preset.saved_at is not None:
        lines.append(f"saved_at = {_toml_string(preset.saved_at)}")
    lines += ["", "# MPC weights, one value per joint (controllers.gains)", "[weights]"]
    lines += [f"{name} = {_toml_value([float(v) for v in values])}" for name, values in preset.weights.items()]
    if preset.adaptive_gains is not None:
        lines += ["", "# adaptive gains (controllers.adaptive.AdaptiveGains): per adapted link, "
                  "per link and regressor element", "[adaptive_gains]"]
        lines += [f"{name} = {_toml_value(value)}" for name, value in preset.adaptive_gains.items()]
    return "\n".join(lines) + "\n"


def _from_toml(name: str, text: str) -> Preset:
    """A preset from its file text; checks the layout (the values are checked by :func:`check_preset`)."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise PresetError(f"preset {name!r} is not valid TOML: {err}") from None
    unknown = sorted(set(doc) - set(_KEYS))
    if unknown:
        raise PresetError(f"preset {name!r}: unknown key(s) {', '.join(unknown)}; a preset has {', '.join(_KEYS)}")
    if doc.get("format") != FORMAT_VERSION:
        raise PresetError(f"preset {name!r}: format = {doc.get('format')!r}; this console reads format = "
                          f"{FORMAT_VERSION}")
    for key in ("plant", "controller"):
        if not isinstance(doc.get(key), str):
            raise PresetError(f"preset {name!r}: {key} must be a string, got {doc.get(key)!r}")
    for key in ("law", "saved_at"):
        if key in doc and not isinstance(doc[key], str):
            raise PresetError(f"preset {name!r}: {key} must be a string, got {doc[key]!r}")
    weights = doc.get("weights")
    if not isinstance(weights, dict):
        raise PresetError(f"preset {name!r}: needs a [weights] table (one list per gain, one value per joint)")
    adaptive = doc.get("adaptive_gains")
    if adaptive is not None and not isinstance(adaptive, dict):
        raise PresetError(f"preset {name!r}: adaptive_gains must be a table")
    return Preset(name=name, plant=doc["plant"], controller=doc["controller"], weights=dict(weights),
                  law=doc.get("law"), adaptive_gains=None if adaptive is None else dict(adaptive),
                  saved_at=doc.get("saved_at"))


# -- the folder --------------------------------------------------------------------------


@dataclass
class PresetStore:
    """The presets in ``folder`` (created at the first save)."""

    folder: Path = field(default_factory=lambda: DEFAULT_PRESETS_DIR)

    def __post_init__(self) -> None:
        self.folder = Path(self.folder)

    def path(self, name: object) -> Path:
        """The file of preset ``name``, checked to be a plain name inside the folder.

        Raises:
            UnsafeNameError (a ValueError): not a plain name, or a link out of the folder.
        """
        return safe_path(self.folder, name, suffix=SUFFIX, what="preset")

    def names(self) -> list[str]:
        """The saved presets' names, sorted (files that are not plain names are left out)."""
        if not self.folder.is_dir():
            return []
        out = []
        for path in self.folder.glob(f"*{SUFFIX}"):
            try:
                out.append(safe_stem(path.name, suffix=SUFFIX))
            except ValueError:
                continue
        return sorted(out)

    def list(self) -> list[dict[str, Any]]:
        """Every saved preset's summary (name, plant, controller, law, saved_at), with ``error``
        saying why a file does not read as a preset (None when it does)."""
        out = []
        for name in self.names():
            try:
                out.append({**self.read(name).summary(), "error": None})
            except (PresetError, PresetNotFoundError, ValueError, OSError) as err:
                out.append({"name": name, "plant": None, "controller": None, "law": None, "saved_at": None,
                            "error": str(err)})
        return out

    def read(self, name: object) -> Preset:
        """Preset ``name`` as saved (its layout checked, not yet its values).

        Raises:
            UnsafeNameError: not a plain name. PresetNotFoundError: no such file.
            PresetError: not a preset file (bad TOML, missing or unknown keys).
        """
        path = self.path(name)
        stem = path.name[: -len(SUFFIX)]
        if not path.is_file():
            known = ", ".join(self.names()) or "none"
            raise PresetNotFoundError(f"no saved preset {stem!r} in {self.folder}; saved: {known}")
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            raise PresetError(f"preset {stem!r} is not UTF-8 text") from None
        return _from_toml(stem, text)

    def write(self, preset: Preset) -> Path:
        """Write ``preset`` (replacing a file of its name) atomically: a reader never sees half a file."""
        path = self.path(preset.name)
        self.folder.mkdir(parents=True, exist_ok=True)
        text = to_toml(preset)
        fd, tmp = tempfile.mkstemp(dir=self.folder, prefix=".preset-", suffix=".tmp")
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(text)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path

    def delete(self, name: object) -> Preset | None:
        """Remove preset ``name``; returns what it held (None if it did not read as a preset).

        Raises:
            UnsafeNameError: not a plain name. PresetNotFoundError: no such file.
        """
        path = self.path(name)
        if not path.is_file():
            known = ", ".join(self.names()) or "none"
            raise PresetNotFoundError(f"no saved preset {path.name[: -len(SUFFIX)]!r}; saved: {known}")
        try:
            preset: Preset | None = self.read(name)
        except PresetError:
            preset = None
        path.unlink()
        return preset


# -- the runtime ---------------------------------------------------------------------------


def capture_preset(runtime: Runtime, name: str) -> Preset:
    """What runs now as preset ``name``: the plant, the mode, the weights and, in an adaptive
    mode, the law and the adaptive gains."""
    name = safe_stem(name, suffix=SUFFIX, what="preset")
    mode = runtime.controller
    adaptive = mode in ADAPTIVE_MODES
    return Preset(
        name=name,
        plant=runtime.plant,
        controller=mode,
        weights=weights_dict(runtime.weights),
        law=runtime.law if adaptive else None,
        adaptive_gains=adaptive_gains_dict(runtime.adaptive_gains) if adaptive else None,
        saved_at=dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
    )


def _exact_keys(preset: Preset, table: str, given: Mapping[str, Any], wanted: Sequence[str]) -> None:
    """Refuse a table that lacks or adds keys: a preset sets every gain, so loading it is repeatable."""
    missing = [k for k in wanted if k not in given]
    extra = sorted(set(given) - set(wanted))
    if missing or extra:
        parts = ([f"lacks {', '.join(missing)}"] if missing else []) + (
            [f"has unknown {', '.join(extra)}"] if extra else [])
        raise PresetError(f"preset {preset.name!r}: [{table}] {' and '.join(parts)}; on {preset.plant} it "
                          f"needs exactly {', '.join(wanted)}")


def check_preset(runtime: Runtime, preset: Preset) -> tuple[MPCWeights, AdaptiveGains | None]:
    """The weights and adaptive gains ``preset`` sets on ``runtime``'s plant, checked by their schemas.

    Raises:
        PresetError: another plant, a mode the plant does not offer, an unknown law, a
            missing or unknown gain, a wrong number of values, NaN/inf or a negative value;
            the message names the preset, the gain and the joint.
    """
    if preset.plant != runtime.plant:
        raise PresetError(f"preset {preset.name!r} was saved on {preset.plant}; the running plant is "
                          f"{runtime.plant}: switch to {preset.plant} first (nothing changed)")
    if preset.controller not in runtime.controller_names:
        raise PresetError(f"preset {preset.name!r}: controller {preset.controller!r} is not a mode of "
                          f"{runtime.plant} ({', '.join(runtime.controller_names)})")
    _exact_keys(preset, "weights", preset.weights, [f.name for f in runtime.gain_fields()])
    try:
        weights = patch_weights(runtime.weights, preset.weights, runtime.info.joint_names)
    except ValueError as err:
        raise PresetError(f"preset {preset.name!r}: {err}") from None
    adaptive: AdaptiveGains | None = None
    if preset.controller in ADAPTIVE_MODES:
        if preset.law is not None and preset.law not in ADAPTIVE_LAWS:
            raise PresetError(f"preset {preset.name!r}: unknown adaptive law {preset.law!r}; "
                              f"the laws are {', '.join(ADAPTIVE_LAWS)}")
        if preset.adaptive_gains is not None:
            _exact_keys(preset, "adaptive_gains", preset.adaptive_gains, list(AdaptiveGains.model_fields))
            try:
                adaptive = patch_adaptive_gains(runtime.adaptive_gains, preset.adaptive_gains,
                                                runtime.adaptive_links(), runtime.adaptive_layout())
            except ValueError as err:
                raise PresetError(f"preset {preset.name!r}: {err}") from None
    elif preset.law is not None or preset.adaptive_gains is not None:
        raise PresetError(f"preset {preset.name!r}: law and [adaptive_gains] belong to the adaptive modes "
                          f"({', '.join(ADAPTIVE_MODES)}), not to {preset.controller}")
    return weights, adaptive


def apply_preset(runtime: Runtime, preset: Preset) -> None:
    """Check ``preset`` (:func:`check_preset`), then select its mode (unless it runs already),
    its weights, its adaptive gains and its law, from the next control tick on."""
    weights, adaptive = check_preset(runtime, preset)
    if runtime.controller != preset.controller:
        runtime.set_controller(preset.controller)
    runtime.set_weights(weights)
    if adaptive is not None:
        runtime.patch_adaptive_gains(adaptive.model_dump())
    if preset.law is not None and runtime.law != preset.law:
        runtime.set_law(preset.law)


def save_preset(runtime: Runtime, store: PresetStore, name: str) -> Preset:
    """Save what runs now as preset ``name`` (a file of that name is replaced)."""
    preset = capture_preset(runtime, name)
    store.write(preset)
    return preset


def load_preset(runtime: Runtime, store: PresetStore, name: str) -> Preset:
    """Read preset ``name`` and apply it (:func:`apply_preset`); on any error nothing changes."""
    preset = store.read(name)
    apply_preset(runtime, preset)
    return preset


def reset_gains(runtime: Runtime, weight_set: str | None = None) -> tuple[MPCWeights, AdaptiveGains | None]:
    """The weights to the named set (:data:`controllers.gains.WEIGHT_SETS`: ``tuned`` or
    ``thesis``; default: the one the console started with, :meth:`Runtime.default_weights`), and
    the adaptive gains (on a plant with an adaptive controller) back to their defaults
    (:func:`controllers.adaptive.default_adaptive_gains` for the law asked for last); the mode,
    theta and the goal are kept. Returns what was set.

    Raises:
        ValueError: an unknown weight set (nothing changed)."""
    weights = runtime.set_weights(runtime.default_weights(weight_set))
    try:
        defaults = runtime.default_adaptive_gains()
    except AdaptiveInactiveError:
        return weights, None
    return weights, runtime.patch_adaptive_gains(defaults.model_dump())
