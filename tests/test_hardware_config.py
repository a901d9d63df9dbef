"""Hardware files (plant/hardware/config.py): the shipped examples, every kind
of bad file, and the raw <-> kPa pressure calibration."""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

import plant
from plant.hardware.config import (
    PSI_KPA,
    HardwareConfigError,
    example_path,
    load_hardware_config,
    parse_hardware_config,
)
from plant.hardware.kinematics import DEFAULT_MOUNTS, SensorKinematics


def _example(name: str) -> dict:
    return tomllib.loads(example_path(name).read_text())


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v + '"'
    if isinstance(v, float):
        return "nan" if math.isnan(v) else repr(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    return str(v)


def _write_toml(data: dict, path: Path) -> Path:
    """A minimal TOML writer (inline tables; enough for these files)."""
    lines = []
    for k, v in data.items():
        if k == "sensors":
            continue
        lines.append(f"{k} = {_toml_value(v)}")
    for s in data.get("sensors", []):
        lines.append("[[sensors]]")
        lines.extend(f"{k} = {_toml_value(v)}" for k, v in s.items())
    path.write_text("\n".join(lines) + "\n")
    return path


# -- the examples --------------------------------------------------------------------------
@pytest.mark.parametrize("name", plant.PLANT_NAMES)
def test_examples_load(name):
    cfg = load_hardware_config(example_path(name))
    assert cfg.plant == name and cfg.path == example_path(name)
    assert cfg.rosbridge.host == "127.0.0.1" and cfg.rosbridge.port == 9090
    assert cfg.topics.heartbeat.name == "/softarm/heartbeat" and cfg.topics.heartbeat.type == "std_msgs/UInt32"
    model = plant.load_model(name)
    if name == "baxter":
        assert cfg.topics.joint_states.type == "sensor_msgs/JointState"
        assert cfg.topics.joint_command.name == "/robot/limb/right/joint_command"
        assert cfg.safety.safe_state == "hold" and cfg.n_chambers == 0 and cfg.sensors == []
        with pytest.raises(ValueError, match="no pressure chambers"):
            cfg.pressures_kpa(np.zeros(2))
    else:
        assert cfg.safety.safe_state == "vent"
        assert cfg.n_chambers == model.n_inputs
        assert cfg.safety.max_pressure_kpa <= float(model.u_max.max())
        assert sorted(cfg.raw_index) == list(range(cfg.n_chambers))
    # the example mounts are the kinematics' defaults, so that for_plant(name) matches the file
    kin = SensorKinematics.for_plant(name, cfg)
    assert kin.mounts == SensorKinematics.for_plant(name).mounts
    assert {(m.name, m.link) for m in DEFAULT_MOUNTS[name]} == {(s.name, s.link) for s in cfg.sensors}


def test_examples_comment_every_key():
    """Each key = value line of the shipped files says what it is and its
    unit (a # comment on the line; a list split over two lines has it on its
    last line)."""
    for name in plant.PLANT_NAMES:
        lines = example_path(name).read_text().splitlines()
        for i, line in enumerate(lines):
            s = line.strip()
            if "=" in s and not s.startswith("#") and not s.startswith("["):
                ends_list = s.endswith(",")  # first line of a two-line list: its last line has the comment
                assert "#" in s or ends_list, f"{name}.toml line {i + 1}: {s}"


def test_kpa_calibration_of_the_examples():
    grub = load_hardware_config(example_path("grub"))
    # a 0-5 V, 0-20 psi gauge sensor: 5 V is 20 psi, 2.5 V is 10 psi
    np.testing.assert_allclose(grub.pressures_kpa(np.array([5.0, 2.5])), [20 * PSI_KPA, 10 * PSI_KPA], rtol=1e-6)
    kl = load_hardware_config(example_path("king-louie"))
    # the thesis's Honeywell HSC, 100 psi, transfer function 10-90 % of 2^14 counts
    counts = np.full(8, 0.1 * 2**14)
    np.testing.assert_allclose(kl.pressures_kpa(counts), 0.0, atol=1e-3)
    counts[kl.raw_index[2]] = 0.9 * 2**14  # kl_elbow's p+ at full scale
    kpa = kl.pressures_kpa(counts)
    assert kpa[2] == pytest.approx(100 * PSI_KPA, rel=1e-6) and np.allclose(np.delete(kpa, 2), 0.0, atol=1e-3)


def test_raw_from_kpa_inverts_pressures_kpa(tmp_path):
    data = _example("king-louie")
    data["calibration"]["gain_kpa_per_raw"] = [0.05, 0.06, 0.07, 0.08, -0.05, 0.055, 0.065, 0.075]
    data["calibration"]["offset_kpa"] = [-80.0, -81.0, -82.0, -83.0, 84.0, -85.0, -86.0, -87.0]
    data["mapping"]["raw_channels"] = 10  # two channels that belong to no chamber
    perm = [7, 2, 9, 0, 4, 1, 3, 5]
    for k, j in enumerate(plant.load_model("king-louie").joint_names):
        data["mapping"]["chambers"][j] = {"plus": perm[k], "minus": perm[k + 4]}
    cfg = load_hardware_config(_write_toml(data, tmp_path / "kl.toml"))
    np.testing.assert_array_equal(cfg.raw_index, perm)
    kpa = np.linspace(0.0, 137.9, 8)
    raw = cfg.raw_from_kpa(kpa)
    assert raw.shape == (10,) and raw[6] == 0.0 and raw[8] == 0.0
    np.testing.assert_allclose(cfg.pressures_kpa(raw), kpa, atol=1e-9)
    # the mapping is applied, not just the calibration: chamber 0 reads channel 7
    assert raw[7] == pytest.approx((kpa[0] + 80.0) / 0.05)
    with pytest.raises(ValueError, match="10 values"):
        cfg.pressures_kpa(np.zeros(8))
    with pytest.raises(ValueError, match="one pressure per chamber"):
        cfg.raw_from_kpa(np.zeros(10))
    nan = raw.copy()
    nan[7] = np.nan
    assert np.isnan(cfg.pressures_kpa(nan)[0]) and np.all(np.isfinite(cfg.pressures_kpa(nan)[1:]))


# -- bad files ------------------------------------------------------------------------------
def _set(path: str, value):
    def edit(d):
        *head, last = path.split(".")
        for k in head:
            d = d[int(k)] if k.isdigit() else d[k]
        if last.isdigit():
            d[int(last)] = value
        else:
            d[last] = value

    return edit


def _drop(path: str):
    def edit(d):
        *head, last = path.split(".")
        for k in head:
            d = d[int(k)] if k.isdigit() else d[k]
        del d[int(last) if last.isdigit() else last]

    return edit


BAD = [
    # (plant, edit, key named, words in the message)
    ("grub", _set("colour", "red"), "colour", "unknown key"),
    ("grub", _set("rosbridge.hots", "x"), "rosbridge.hots", "unknown key"),
    ("king-louie", _set("topics.trackers.hand.qos", 1), "topics.trackers.hand.qos", "unknown key"),
    ("grub", _set("safety.heartbeat_s", 0.1), "safety.heartbeat_s", "unknown key"),
    ("grub", _drop("topics.imu"), "topics.imu", "missing"),
    ("king-louie", _drop("topics.desired_pressures"), "topics.desired_pressures", "missing"),
    ("king-louie", _drop("topics.trackers.forearm"), "topics.trackers.forearm", "missing"),
    ("baxter", _drop("topics.joint_command"), "topics.joint_command", "missing"),
    ("grub", _drop("topics.pressures.rate_hz"), "topics.pressures.rate_hz", "missing"),
    ("baxter", _set("topics.imu", {"name": "/i", "type": "sensor_msgs/Imu", "rate_hz": 100.0}), "topics.imu", "no imu"),
    ("grub", _set("rosbridge.port", "9090"), "rosbridge.port", "integer"),
    ("grub", _set("topics.imu.rate_hz", "fast"), "topics.imu.rate_hz", "number"),
    ("grub", _set("calibration.offset_kpa", 0.0), "calibration.offset_kpa", "list"),
    ("grub", _set("topics.imu.type", "sensor_msgs/MagneticField"), "topics.imu.type", "sensor_msgs/Imu"),
    ("grub", _set("topics.pressures.type", "Float64MultiArray"), "topics.pressures.type", "package/Message"),
    ("grub", _set("topics.pressures.name", "grub pressures"), "topics.pressures.name", "topic name"),
    ("grub", _set("topics.pressures.rate_hz", math.nan), "topics.pressures.rate_hz", "finite"),
    ("grub", _set("calibration.gain_kpa_per_raw.1", math.nan), "calibration.gain_kpa_per_raw[1]", "finite"),
    ("king-louie", _set("sensors.1.rpy_rad", [0.0, math.nan, 0.0]), "sensors[1].rpy_rad[1]", "finite"),
    ("grub", _set("topics.pressures.rate_hz", -1000.0), "topics.pressures.rate_hz", "greater than 0"),
    ("grub", _set("safety.stale_s", -0.05), "safety.stale_s", "greater than 0"),
    ("grub", _set("rosbridge.connect_timeout_s", 0.0), "rosbridge.connect_timeout_s", "greater than 0"),
    ("grub", _set("calibration.gain_kpa_per_raw", [27.579028]), "calibration.gain_kpa_per_raw", "one value per chamber (2"),
    ("king-louie", _set("calibration.offset_kpa", [0.0] * 9), "calibration.offset_kpa", "one value per chamber (8"),
    ("grub", _set("calibration.gain_kpa_per_raw.0", 0.0), "calibration.gain_kpa_per_raw[0]", "gain of 0"),
    ("king-louie", _drop("mapping.chambers.kl_elbow"), "mapping.chambers.kl_elbow", "every joint"),
    ("king-louie", _set("mapping.chambers.kl_wrist", {"plus": 6, "minus": 0}), "mapping.chambers.kl_wrist.minus", "already"),
    ("grub", _set("mapping.chambers.grub_joint", {"plus": 1, "minus": 1}), "mapping.chambers.grub_joint.minus", "already"),
    ("grub", _set("mapping.chambers.grub_joint", {"plus": 0, "minus": 2}), "mapping.chambers.grub_joint.minus", "outside 0..1"),
    ("grub", _set("mapping.chambers.grub_joint", {"plus": 0}), "mapping.chambers.grub_joint.minus", "missing"),
    ("king-louie", _set("mapping.chambers.kl_knee", {"plus": 8, "minus": 9}), "mapping.chambers.kl_knee", "not a joint"),
    ("grub", _drop("mapping"), "mapping", "missing"),
    ("grub", _drop("calibration"), "calibration", "missing"),
    ("baxter", _set("calibration", {"gain_kpa_per_raw": [1.0], "offset_kpa": [0.0]}), "calibration", "no chambers"),
    ("king-louie", _set("sensors.2.link", "kl_foot"), "sensors[2].link", "no link 'kl_foot'"),
    ("king-louie", _set("sensors.2.position_m", [0.0, 0.0]), "sensors[2].position_m", "at least 3"),
    ("king-louie", _drop("sensors.2"), "topics.trackers.forearm", "no [[sensors]] entry"),
    ("king-louie", lambda d: (_drop("sensors.2")(d), _drop("topics.trackers.forearm")(d)), "sensors", "parallel"),
    ("grub", _set("sensors.0.name", "gyro"), "sensors", '"imu"'),
    ("grub", _set("safety.max_pressure_kpa", 200.0), "safety.max_pressure_kpa", "u_max of 137.9"),
    ("grub", _set("safety.safe_state", "explode"), "safety.safe_state", "'vent' or 'hold'"),
    ("baxter", _set("safety.safe_state", "vent"), "safety.safe_state", "no chambers to vent"),
    ("baxter", _set("safety.max_pressure_rate_kpa_s", 10.0), "safety.max_pressure_rate_kpa_s", "no chambers"),
    ("grub", _set("plant", "hal"), "plant", "'grub', 'king-louie' or 'baxter'"),
    ("grub", _drop("plant"), "plant", "missing"),
]


@pytest.mark.parametrize("plant_name, edit, key, words", BAD, ids=[f"{b[0]}:{b[2]}:{b[3]}" for b in BAD])
def test_bad_files_name_the_key(plant_name, edit, key, words, tmp_path):
    data = copy.deepcopy(_example(plant_name))
    edit(data)
    path = _write_toml(data, tmp_path / "bad.toml")
    with pytest.raises(HardwareConfigError) as info:
        load_hardware_config(path)
    err = info.value
    assert isinstance(err, ValueError)
    assert key in [k for k, _ in err.problems], err.problems
    assert str(path) in str(err) and key in str(err)
    assert words in str(err), str(err)


def test_several_problems_are_all_reported(tmp_path):
    data = _example("grub")
    data["rosbridge"]["port"] = "x"
    data["safety"]["stale_s"] = math.nan
    data["extra"] = 1
    with pytest.raises(HardwareConfigError) as info:
        parse_hardware_config(data, tmp_path / "x.toml")
    keys = [k for k, _ in info.value.problems]
    assert {"rosbridge.port", "safety.stale_s", "extra"} <= set(keys)


def test_unreadable_and_malformed_files(tmp_path):
    with pytest.raises(HardwareConfigError, match="cannot read"):
        load_hardware_config(tmp_path / "nope.toml")
    path = tmp_path / "broken.toml"
    path.write_text('plant = "grub"\n[rosbridge\n')
    with pytest.raises(HardwareConfigError, match="not valid TOML"):
        load_hardware_config(path)


def test_defaults_depend_on_the_plant(tmp_path):
    data = _example("grub")
    del data["safety"]
    del data["rosbridge"]
    cfg = load_hardware_config(_write_toml(data, tmp_path / "g.toml"))
    assert cfg.rosbridge.host == "127.0.0.1" and cfg.rosbridge.port == 9090
    assert cfg.safety.safe_state == "vent" and cfg.safety.stale_s == 0.05
    assert cfg.safety.max_pressure_kpa == pytest.approx(137.9)
    assert cfg.safety.max_joint_jump_deg == 20.0 and cfg.safety.max_pressure_rate_kpa_s > 0
    data = _example("baxter")
    del data["safety"]
    cfg = load_hardware_config(_write_toml(data, tmp_path / "b.toml"))
    assert cfg.safety.safe_state == "hold" and cfg.safety.max_pressure_kpa is None


def test_config_mounts_drive_the_kinematics(tmp_path):
    """A mount in the file is the mount the kinematics uses."""
    data = _example("king-louie")
    data["sensors"][3]["rpy_rad"] = [0.3, -0.2, 1.0]
    data["sensors"][3]["position_m"] = [0.0, 0.05, -0.10]
    cfg = load_hardware_config(_write_toml(data, tmp_path / "kl.toml"))
    kin = SensorKinematics.for_plant("king-louie", cfg)
    assert kin.mounts[3].rpy_rad == (0.3, -0.2, 1.0)
    q = np.array([0.2, 0.9, -0.4, 0.6])
    np.testing.assert_allclose(kin.joint_angles(kin.poses(q)), q, atol=1e-9)
    default = SensorKinematics.for_plant("king-louie")
    assert not np.allclose(kin.poses(q)["hand"][1], default.poses(q)["hand"][1])
    with pytest.raises(ValueError, match="not 'grub'"):
        SensorKinematics.for_plant("grub", cfg)
