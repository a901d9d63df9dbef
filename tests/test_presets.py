"""Presets (console.presets, console.api_presets) and safe file names (console.safe_names).

A preset saved and loaded back gives the very same gains; a file that is not a preset,
or a preset of another plant, is refused with the reason and nothing changes; "reset
to defaults" gives the controller's default weights and adaptive gains back; names
that try to leave their folder are refused (presets and theta files alike).
"""

from __future__ import annotations

import math
import tomllib
import urllib.parse
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from conftest import SimRuntime, assert_refused

from controllers.adaptive import default_adaptive_gains
from controllers.gains import TUNED_WEIGHTS, PressureMPCWeights
from console.app import create_app
from console.presets import Preset, PresetStore, _from_toml, to_toml
from console.runtime import Runtime
from console.safe_names import MAX_NAME_LENGTH, UnsafeNameError, safe_path, safe_stem

# Names that try to get out of their folder, or are not plain names.
BAD_NAMES = ("../x", "..%2fx", "..%2F..%2Fetc%2Fpasswd", "/etc/passwd", "a/../../b", "a\\..\\b", "x\x00y", "..",
             ".hidden", "", "   ", "x" * (MAX_NAME_LENGTH + 1), "x" * 5000, "C:\\Windows", "name with spaces",
             "semi;colon", "\u00e9t\u00e9")


@pytest.fixture
def kl(tmp_path: Path) -> Iterator[tuple[Runtime, TestClient, Path]]:
    """King Louie under MRAC/MPC; presets and theta files in temporary folders."""
    folder = tmp_path / "presets"
    with SimRuntime("king-louie", controller="mrac-mpc", theta_dir=tmp_path / "theta") as rt, \
            TestClient(create_app(rt, None, presets=PresetStore(folder))) as client:
        yield rt, client, folder


def _snapshot(rt: Runtime) -> tuple:
    return rt.controller, rt.law, rt.weights, rt.adaptive_gains


# -- round trip -------------------------------------------------------------------------


def test_a_saved_preset_loads_back_to_identical_gains(kl) -> None:
    rt, client, folder = kl
    odd = {"alpha": [10.5, 0.1 + 0.2, 3.0e-7, 99.0], "beta": [0.7, 1.0 / 3.0, 2.0, 0.0],
           "gamma": [0.0, 5e-5, 1e-9, 0.01], "p_target_kpa": [35.0, 40.25, 20.0, 137.9]}
    assert client.patch("/api/gains", json=odd).status_code == 200
    assert client.patch("/api/adaptive/gains", json={"gamma": 123.456, "sigma": [0.5, 0.25, 1.0, 2.0],
                                                     "alpha_ref": [1.5, 2.5, 3.5, 0.7],
                                                     "deadband_deg": 0.3}).status_code == 200
    saved = _snapshot(rt)
    response = client.put("/api/presets/tuned-kl")
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["plant"] == "king-louie" and body["controller"] == "mrac-mpc" and body["law"] == "mrac-mpc"
    assert (folder / "tuned-kl.toml").is_file()
    doc = tomllib.loads((folder / "tuned-kl.toml").read_text())  # plain TOML anyone can read
    assert doc["weights"]["alpha"] == odd["alpha"] and doc["adaptive_gains"]["deadband_deg"] == 0.3

    # move everything away: other mode, defaults
    assert client.put("/api/controller", json={"name": "fs-mpc"}).status_code == 200
    assert client.post("/api/gains/reset").status_code == 200
    assert _snapshot(rt) != saved

    response = client.post("/api/presets/tuned-kl/load")
    assert response.status_code == 200, response.text
    assert _snapshot(rt) == saved  # identical, to the last bit
    assert client.get("/api/gains").json() == odd
    assert client.get("/api/presets/tuned-kl").json() == body


def test_listing_showing_and_deleting(kl) -> None:
    rt, client, folder = kl
    assert client.get("/api/presets").json() == {"directory": str(folder), "presets": []}
    assert client.put("/api/presets/b").status_code == 200
    assert client.put("/api/presets/a.toml").status_code == 200  # the suffix is optional
    folder.joinpath("broken.toml").write_text("format = [")
    listed = client.get("/api/presets").json()["presets"]
    assert [p["name"] for p in listed] == ["a", "b", "broken"]
    assert listed[0]["plant"] == "king-louie" and listed[0]["error"] is None
    assert "not valid TOML" in listed[2]["error"]
    missing = client.get("/api/presets/nope")
    assert missing.status_code == 404 and "a, b, broken" in missing.json()["detail"]
    assert client.post("/api/presets/nope/load").status_code == 404
    assert client.delete("/api/presets/nope").status_code == 404
    deleted = client.delete("/api/presets/a")
    assert deleted.status_code == 200 and deleted.json()["name"] == "a"
    assert not (folder / "a.toml").exists()
    assert [p["name"] for p in client.get("/api/presets").json()["presets"]] == ["b", "broken"]


def test_a_non_adaptive_preset_holds_no_adaptive_gains(kl) -> None:
    rt, client, folder = kl
    assert client.put("/api/controller", json={"name": "ts-mpc"}).status_code == 200
    assert client.patch("/api/gains", json={"beta": 2.0}).status_code == 200
    body = client.put("/api/presets/ts").json()
    assert body["controller"] == "ts-mpc" and body["law"] is None and body["adaptive_gains"] is None
    assert "adaptive_gains" not in tomllib.loads((folder / "ts.toml").read_text())
    assert client.put("/api/controller", json={"name": "mrac-mpc"}).status_code == 200
    assert client.post("/api/presets/ts/load").status_code == 200
    assert rt.controller == "ts-mpc" and rt.weights.beta == (2.0,) * 4


def test_toml_floats_read_back_exactly() -> None:
    values = [0.1 + 0.2, 1e-5, 5e-324, 1.7976931348623157e308, 123456789.123456789, 0.0, 2.0 ** -40]
    preset = Preset(name="p", plant="grub", controller="ct-mpc", weights={"alpha": values}, law=None,
                    adaptive_gains=None, saved_at="2026-01-01T00:00:00+00:00")
    back = _from_toml("p", to_toml(preset))
    assert back == preset
    assert all(a == b and type(b) is float for a, b in zip(back.weights["alpha"], values))
    nested = Preset(name="q", plant="king-louie", controller="mrac-mpc", weights={"alpha": [1.0]},
                    law="none", adaptive_gains={"gamma": [[1.0, 2.5], [3.0]], "deadband_deg": 1.0})
    assert _from_toml("q", to_toml(nested)) == nested
    with pytest.raises(ValueError, match="finite"):
        to_toml(Preset(name="n", plant="grub", controller="ct-mpc", weights={"alpha": [math.nan]}))


# -- refusals -----------------------------------------------------------------------------


_WEIGHT_KEYS = ("alpha", "beta", "gamma", "p_target_kpa", "kappa")


def _kl_preset(**changes: str | None) -> str:
    """A valid King Louie ct-mpc preset file with ``changes`` (key -> TOML value text; None drops
    the key); gain names go into [weights], the others at the top."""
    top = {"format": "1", "plant": '"king-louie"', "controller": '"ct-mpc"'}
    weights = {"alpha": "[10.0, 10.0, 10.0, 10.0]", "beta": "[0.7, 0.7, 0.7, 0.7]",
               "gamma": "[0.0, 0.0, 0.0, 0.0]", "p_target_kpa": "[35.0, 35.0, 35.0, 35.0]"}
    for key, value in changes.items():
        (weights if key in _WEIGHT_KEYS else top)[key] = value
    lines = [f"{k} = {v}" for k, v in top.items() if v is not None] + ["[weights]"]
    lines += [f"{k} = {v}" for k, v in weights.items() if v is not None]
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize(("text", "words"), [
    ("format = [", ("not valid TOML",)),
    ("format = 1\nplant = \"king-louie\"\ncontroller = \"ct-mpc\"\n", ("[weights]",)),
    (_kl_preset(format="2"), ("format",)),
    (_kl_preset(plant="3"), ("plant", "string")),
    (_kl_preset(colour='"red"'), ("unknown key", "colour")),
    (_kl_preset(controller='"pid"'), ("pid", "not a mode")),
    (_kl_preset(alpha=None), ("lacks alpha",)),
    (_kl_preset(kappa="[1.0, 1.0, 1.0, 1.0]"), ("unknown kappa",)),
    (_kl_preset(alpha="[10.0, 10.0]"), ("alpha", "2 values", "4 joints")),
    (_kl_preset(alpha="[10.0, nan, 10.0, 10.0]"), ("alpha[1]", "finite")),
    (_kl_preset(beta="[0.7, 0.7, inf, 0.7]"), ("beta[2]", "finite")),
    (_kl_preset(gamma="[0.0, -1.0, 0.0, 0.0]"), ("gamma[1]", ">= 0")),
    (_kl_preset(alpha='"high"'), ("alpha", "list")),
    (_kl_preset(law='"mrac-mpc"'), ("adaptive modes",)),
])
def test_a_bad_file_is_refused_with_the_reason_and_nothing_changes(kl, text: str, words: tuple[str, ...]) -> None:
    rt, client, folder = kl
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "bad.toml").write_text(text)
    before = _snapshot(rt)
    assert_refused(client.post("/api/presets/bad/load"), "bad", *words)
    assert _snapshot(rt) == before


def test_bad_adaptive_gains_in_a_preset_are_refused(kl) -> None:
    rt, client, folder = kl
    assert client.put("/api/presets/good").status_code == 200
    text = (folder / "good.toml").read_text()
    before = _snapshot(rt)
    for old, new, words in (("deadband_deg = 1.0", "deadband_deg = -1.0", ("deadband_deg", ">= 0")),
                            ("forgetting = 0.999", "forgetting = 2.0", ("forgetting", "<= 1")),
                            ("deadband_deg = 1.0\n", "", ("lacks deadband_deg",)),
                            ('law = "mrac-mpc"', 'law = "magic"', ("unknown adaptive law", "magic"))):
        assert old in text
        (folder / "bad.toml").write_text(text.replace(old, new))
        assert_refused(client.post("/api/presets/bad/load"), *words)
        assert _snapshot(rt) == before


def test_a_preset_of_another_plant_is_refused(kl, tmp_path: Path) -> None:
    rt, client, folder = kl
    with SimRuntime("grub", controller="ct-mpc", warm_up=False) as grub:
        with TestClient(create_app(grub, None, presets=PresetStore(folder))) as grub_client:
            assert grub_client.patch("/api/gains", json={"alpha": 42}).status_code == 200
            assert grub_client.put("/api/presets/grub-tuned").status_code == 200
    before = _snapshot(rt)
    detail = assert_refused(client.post("/api/presets/grub-tuned/load"), "grub-tuned", "grub", "king-louie")
    assert "switch to grub" in detail
    assert _snapshot(rt) == before
    assert client.put("/api/plant", json={"name": "grub"}).status_code == 200
    assert client.post("/api/presets/grub-tuned/load").status_code == 200
    assert rt.weights.alpha == (42.0,)


def test_reset_gives_the_default_weights_and_adaptive_gains(kl) -> None:
    rt, client, _folder = kl
    started = rt.weights
    assert client.patch("/api/gains", json={"alpha": 1, "gamma": 0, "p_target_kpa": 50}).status_code == 200
    assert client.patch("/api/adaptive/gains", json={"gamma": 5, "sigma": 3, "deadband_deg": 2}).status_code == 200
    response = client.post("/api/gains/reset")
    assert response.status_code == 200, response.text
    tuned = TUNED_WEIGHTS["king-louie"]
    assert rt.weights == started and rt.weights.alpha == tuned["alpha"]  # the simulated plant starts on tuned
    assert client.get("/api/gains").json() == response.json()["weights"]
    response = client.post("/api/gains/reset?weights=thesis")
    assert response.status_code == 200, response.text
    rest_kpa = float(rt.rest_input()[0])  # the rest pressure (35 kPa on King Louie)
    expected = PressureMPCWeights(alpha=(10.0,) * 4, beta=(0.7,) * 4, gamma=(5e-5,) * 4, p_target_kpa=(rest_kpa,) * 4)
    assert rt.weights == expected  # the thesis's weights (Sec 3.4.2)
    assert client.get("/api/gains").json() == response.json()["weights"]
    refused = client.post("/api/gains/reset?weights=fast")
    assert refused.status_code == 422 and "tuned" in refused.text and rt.weights == expected
    defaults = default_adaptive_gains(rt.adaptive_layout(), "king-louie", "mrac-mpc")
    assert rt.adaptive_gains == defaults
    assert response.json()["adaptive_gains"] == client.get("/api/adaptive/gains").json()
    assert rt.controller == "mrac-mpc"  # the mode is kept


def test_reset_follows_the_running_law(kl) -> None:
    rt, client, _folder = kl
    assert client.put("/api/controller", json={"name": "composite-mpc"}).status_code == 200
    assert client.patch("/api/adaptive/gains", json={"gamma": 77}).status_code == 200
    assert client.post("/api/gains/reset").status_code == 200
    assert rt.adaptive_gains == default_adaptive_gains(rt.adaptive_layout(), "king-louie", "composite-mpc")


# -- names ----------------------------------------------------------------------------------


@pytest.mark.parametrize("name", [n for n in BAD_NAMES if n])  # "" is GET /api/presets/ itself
def test_preset_names_cannot_leave_the_folder(kl, tmp_path: Path, name: str) -> None:
    rt, client, folder = kl
    quoted = urllib.parse.quote(name, safe="")
    before = _snapshot(rt)
    for method, path in (("PUT", f"/api/presets/{quoted}"), ("GET", f"/api/presets/{quoted}"),
                         ("POST", f"/api/presets/{quoted}/load"), ("DELETE", f"/api/presets/{quoted}")):
        response = client.request(method, path)
        assert 400 <= response.status_code < 500, (method, name, response.text)
        assert isinstance(response.json()["detail"], str) and response.json()["detail"]
    assert _snapshot(rt) == before
    assert not folder.exists() or list(folder.iterdir()) == []  # nothing written
    assert sorted(p.name for p in tmp_path.iterdir()) in (["presets", "theta"], ["theta"], [])  # nor beside it


@pytest.mark.parametrize("name", BAD_NAMES)
def test_theta_names_cannot_leave_the_folder(kl, name: str) -> None:
    rt, client, _folder = kl
    for path in ("/api/theta/load", "/api/theta/save"):
        response = client.post(path, json={"name": name})
        if name == "" and path == "/api/theta/save":
            assert response.status_code == 200  # an empty name saves under the time now
            continue
        assert_refused(response, "theta file name")


def test_safe_names() -> None:
    assert safe_stem("theta_m0") == "theta_m0"
    assert safe_stem(" run-1.v2.json ", suffix=".json") == "run-1.v2"
    assert safe_stem("x" * MAX_NAME_LENGTH) == "x" * MAX_NAME_LENGTH
    for bad in BAD_NAMES:
        with pytest.raises(UnsafeNameError, match="letters, digits|empty|characters"):
            safe_stem(bad, what="preset")
    with pytest.raises(UnsafeNameError, match="must be a string"):
        safe_stem(["a"])  # type: ignore[arg-type]
    long_error = str(pytest.raises(UnsafeNameError, safe_stem, "x" * 5000).value)
    assert len(long_error) < 400  # an overlong name is not echoed in full


def test_a_link_out_of_the_folder_is_refused(tmp_path: Path) -> None:
    folder = tmp_path / "presets"
    folder.mkdir()
    secret = tmp_path / "secret.toml"
    secret.write_text("format = 1\n")
    (folder / "evil.toml").symlink_to(secret)
    (folder / "inner.toml").write_text("format = 1\n")
    (folder / "alias.toml").symlink_to(folder / "inner.toml")
    with pytest.raises(UnsafeNameError, match="outside"):
        safe_path(folder, "evil", suffix=".toml", what="preset")
    assert safe_path(folder, "alias", suffix=".toml") == folder / "alias.toml"  # a link inside is fine
    assert safe_path(tmp_path / "not-yet", "new", suffix=".toml") == tmp_path / "not-yet" / "new.toml"


def test_a_planted_link_is_refused_over_http(kl, tmp_path: Path) -> None:
    rt, client, folder = kl
    folder.mkdir(parents=True, exist_ok=True)
    outside = tmp_path / "outside.toml"
    outside.write_text(_kl_preset())
    (folder / "evil.toml").symlink_to(outside)
    assert_refused(client.get("/api/presets/evil"), "outside")
    assert_refused(client.post("/api/presets/evil/load"), "outside")
    assert_refused(client.put("/api/presets/evil"), "outside")  # no write through the link
    assert outside.read_text() == _kl_preset()


def test_a_longer_limit_can_be_asked_for(tmp_path: Path) -> None:
    name = "r" * 100
    with pytest.raises(UnsafeNameError, match="at most 80"):
        safe_stem(name)
    assert safe_path(tmp_path, name, suffix=".rrd", max_length=120) == tmp_path / f"{name}.rrd"
    with pytest.raises(UnsafeNameError, match="at most 120"):
        safe_stem("r" * 121, max_length=120)
