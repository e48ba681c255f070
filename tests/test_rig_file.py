"""Tests of gonio.devices.rig_file: reading and checking a rig geometry file (and the packaged reference rig's)."""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path

import pytest

from gonio.devices.rig_file import RigConfigError, default_rig_fields, rig_as_dict, rig_fields
from gonio.devices.rig_model import RigModel
from gonio.devices.sensor import SensorModel

DEG = math.pi / 180
DEFAULT_FILE = resources.files("gonio.devices").joinpath("default_rig.toml")


@pytest.fixture(scope="module")
def rig():
    return RigModel.default()


# -- the default rig file --------------------------------------------------------------------------


def test_default_rig_has_the_documented_values(rig):
    d = rig.as_dict()
    assert d["name"] == "gonio reference rig"
    assert d["settle_time"] == 0.15
    assert d["min_arm_angle"] == pytest.approx(5.0)
    assert d["azimuth_step"] == pytest.approx(5.0)
    assert d["home"] == [0.0, 0.0, 0.0, 30.0]
    assert rig.home_pose_deg == (0.0, 0.0, 0.0, 30.0)  # degrees as written, not through radians and back
    expected = {
        "light_azimuth": (-180, 180, 90, 180),
        "light_elevation": (0, 80, 60, 120),
        "sensor_azimuth": (-150, 150, 90, 180),
        "sensor_elevation": (0, 80, 60, 120),
    }
    assert list(d["axes"]) == list(expected)
    for name, values in expected.items():
        axis = d["axes"][name]
        assert (axis["min"], axis["max"], axis["speed"], axis["accel"]) == pytest.approx(values)
    # radians inside
    assert rig.axis("light_elevation").maximum == pytest.approx(80 * DEG)
    assert rig.axis("sensor_azimuth").speed == pytest.approx(90 * DEG)
    assert rig.min_arm_angle == pytest.approx(5 * DEG)
    assert len(rig.phi_h_candidates) == 72


def test_default_rig_file_is_packaged_and_loads_like_a_lab_file(rig):
    assert DEFAULT_FILE.is_file()
    pyproject = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())
    assert "devices/*.toml" in pyproject["tool"]["setuptools"]["package-data"]["gonio"]
    with resources.as_file(DEFAULT_FILE) as path:
        assert RigModel.load(path) == rig
    assert RigModel.from_dict(rig.as_dict()) == rig
    assert RigModel.default() is rig  # loaded once


# -- bad rig files ---------------------------------------------------------------------------------


def to_toml(data):
    """A tiny TOML writer for the rig structure (top-level scalars, then [axes.<name>] tables)."""

    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return f'"{v}"'
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    lines = [f"{k} = {value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for key, table in data.items():
        if not isinstance(table, dict):
            continue
        nested = {k: v for k, v in table.items() if isinstance(v, dict)}
        flat_items = {k: v for k, v in table.items() if not isinstance(v, dict)}
        if flat_items or not nested:
            lines.append(f"[{key}]")
            lines += [f"{k} = {value(v)}" for k, v in flat_items.items()]
        for name, sub in nested.items():
            lines.append(f"[{key}.{name}]")
            lines += [f"{k} = {value(v)}" for k, v in sub.items()]
    return "\n".join(lines) + "\n"


def edit(path, value):
    """A function that sets (``value``) or deletes (``value is DELETE``) the dotted ``path`` of a rig dict."""

    def apply(data):
        *parents, last = path.split(".")
        table = data
        for p in parents:
            table = table[p]
        if value is DELETE:
            del table[last]
        else:
            table[last] = value
        return data

    return apply


DELETE = object()

BAD_CASES = [
    # (edit, key the message must name)
    (edit("settle_time", DELETE), "settle_time"),
    (edit("min_arm_angle", DELETE), "min_arm_angle"),
    (edit("azimuth_step", DELETE), "azimuth_step"),
    (edit("axes", DELETE), "axes"),
    (edit("axes.sensor_azimuth", DELETE), "axes.sensor_azimuth"),
    (edit("axes.light_elevation.accel", DELETE), "axes.light_elevation.accel"),
    (edit("axes.light_azimuth.min", DELETE), "axes.light_azimuth.min"),
    (edit("settle_time", "fast"), "settle_time"),
    (edit("name", 3), "name"),
    (edit("axes.light_azimuth.min", True), "axes.light_azimuth.min"),
    (edit("axes.sensor_elevation.speed", [1, 2]), "axes.sensor_elevation.speed"),
    (edit("axes.light_elevation", 5), "axes.light_elevation"),
    (edit("axes.light_elevation.min", 80.0), "axes.light_elevation.min"),  # min == max
    (edit("axes.sensor_azimuth.min", 160.0), "axes.sensor_azimuth.min"),   # min > max
    (edit("axes.sensor_azimuth.speed", -90.0), "axes.sensor_azimuth.speed"),
    (edit("axes.light_azimuth.speed", 0), "axes.light_azimuth.speed"),
    (edit("axes.light_elevation.accel", -1.0), "axes.light_elevation.accel"),
    (edit("axes.light_elevation.max", 120.0), "axes.light_elevation.max"),
    (edit("axes.sensor_elevation.min", -5.0), "axes.sensor_elevation.min"),
    (edit("axes.light_azimuth.min", -400.0), "axes.light_azimuth.min"),
    (edit("settle_time", -0.1), "settle_time"),
    (edit("min_arm_angle", -1.0), "min_arm_angle"),
    (edit("min_arm_angle", 180.0), "min_arm_angle"),
    (edit("azimuth_step", 7.0), "azimuth_step"),
    (edit("azimuth_step", 0.0), "azimuth_step"),
    (edit("colour", "blue"), "colour"),
    (edit("axes.light_azimuth.sped", 90.0), "axes.light_azimuth.sped"),
    (edit("axes.turntable", {"min": 0.0, "max": 1.0, "speed": 1.0, "accel": 1.0}), "axes.turntable"),
    (edit("home", DELETE), "home"),                        # required in a file
    (edit("home", [0.0, 0.0, 30.0]), "home"),              # three angles
    (edit("home", "up"), "home"),
    (edit("home", [0.0, "x", 0.0, 30.0]), "home[1]"),
    (edit("home", [0.0, 0.0, 0.0, True]), "home[3]"),
    (edit("home", [0.0, 85.0, 0.0, 30.0]), "home[1]"),     # below the light elevation limit
    (edit("home", [0.0, 0.0, 160.0, 30.0]), "home[2]"),    # beyond the sensor's cable stop
    (edit("home", [-181.0, 0.0, 0.0, 30.0]), "home[0]"),
    (edit("sensor.read_noise", -1.0), "sensor.read_noise"),
    (edit("sensor.read_noise", "5"), "sensor.read_noise"),
    (edit("sensor.electrons_per_count", 0.0), "sensor.electrons_per_count"),
    (edit("sensor.electrons_per_count", math.inf), "sensor.electrons_per_count"),
    (edit("sensor.dark_current", 0.1), "sensor.dark_current"),
    (edit("sensor", 5), "sensor"),
]


@pytest.mark.parametrize("mutate, key", BAD_CASES, ids=[f"{k}-{n}" for n, (_, k) in enumerate(BAD_CASES)])
def test_bad_rig_file_names_file_and_key(tmp_path, rig, mutate, key):
    path = tmp_path / "lab_rig.toml"
    path.write_text(to_toml(mutate(rig.as_dict())))
    with pytest.raises(RigConfigError) as info:
        RigModel.load(path)
    message = str(info.value)
    assert str(path) in message
    assert f"'{key}'" in message
    assert info.value.key == key
    assert isinstance(info.value, ValueError)


def test_the_sensor_table_is_optional_and_gives_the_figures(tmp_path, rig):
    assert rig.sensor == SensorModel.default() and rig.as_dict()["sensor"] == {"read_noise": 5.0,
                                                                                "electrons_per_count": 1.0}
    path = tmp_path / "lab.toml"
    path.write_text(to_toml(edit("sensor", DELETE)(rig.as_dict())))  # a rig file written before the table
    assert RigModel.load(path).sensor == SensorModel.default()
    path.write_text(to_toml(edit("sensor.read_noise", 2.5)(edit("sensor.electrons_per_count", 3)(rig.as_dict()))))
    assert RigModel.load(path).sensor == SensorModel(2.5, 3.0) != rig.sensor
    assert RigModel.load(path) != rig
    path.write_text(to_toml(edit("sensor.read_noise", -1.0)(rig.as_dict())))
    with pytest.raises(RigConfigError, match=r"lab.toml: key 'sensor.read_noise': expected a number of counts \(sd\) "
                                             r"within 0..100000, got -1.0$"):
        RigModel.load(path)


def test_bad_rig_file_messages_say_what_is_accepted(tmp_path, rig):
    path = tmp_path / "r.toml"
    path.write_text(to_toml(edit("axes.light_azimuth.sped", 90.0)(rig.as_dict())))
    with pytest.raises(RigConfigError, match="accepted: min, max, speed, accel"):
        RigModel.load(path)
    path.write_text(to_toml(edit("axes.sensor_azimuth.speed", -90.0)(rig.as_dict())))
    with pytest.raises(RigConfigError, match="positive number"):
        RigModel.load(path)
    path.write_text(to_toml(edit("axes.light_elevation.min", 80.0)(rig.as_dict())))
    with pytest.raises(RigConfigError, match="must be below"):
        RigModel.load(path)


def test_unreadable_or_broken_rig_file(tmp_path):
    broken = tmp_path / "broken.toml"
    broken.write_text("settle_time = = 0.1\n")
    with pytest.raises(RigConfigError, match="not valid TOML") as info:
        RigModel.load(broken)
    assert str(broken) in str(info.value)
    missing = tmp_path / "nowhere.toml"
    with pytest.raises(RigConfigError, match="cannot be read") as info:
        RigModel.load(missing)
    assert str(missing) in str(info.value)
    not_text = tmp_path / "latin1.toml"
    not_text.write_bytes('name = "r\xe9f"\n'.encode("latin-1"))
    with pytest.raises(RigConfigError, match="is not UTF-8 text") as info:
        RigModel.load(not_text)
    assert str(not_text) in str(info.value)


def test_the_example_in_the_default_file_round_trips_through_to_toml(tmp_path, rig):
    path = tmp_path / "copy.toml"
    path.write_text(to_toml(rig.as_dict()))
    assert RigModel.load(path) == rig


# -- the home pose ---------------------------------------------------------------------------------


def test_home_is_required_in_a_file_but_a_dict_without_it_gets_the_reference_rigs(tmp_path, rig):
    """A plan embeds its rig without ``home`` (the plan's ``home_pose_deg`` is its one home pose), and plans
    written before the key existed must still load: a dict may leave it out, a file a person edits may not."""
    data = rig_as_dict(rig)
    del data["home"]
    assert rig_fields(data)["home_pose_deg"] == default_rig_fields()["home_pose_deg"] == (0.0, 0.0, 0.0, 30.0)
    assert RigModel.from_dict(data) == rig
    path = tmp_path / "old_lab_rig.toml"
    path.write_text(to_toml(data))
    with pytest.raises(RigConfigError, match="missing; expected four angles in degrees") as info:
        RigModel.load(path)
    assert info.value.key == "home"
    # an old plan's rig whose sensor range excludes the reference home pose still loads (unchecked, as before)
    data["axes"]["sensor_azimuth"].update(min=10.0, max=120.0)
    assert RigModel.from_dict(data).home_pose_deg == (0.0, 0.0, 0.0, 30.0)
    data["home"] = [0.0, 0.0, 0.0, 30.0]  # given, it is checked
    with pytest.raises(RigConfigError, match="sensor_azimuth 0 is outside the axis' limits 10..120") as info:
        RigModel.from_dict(data)
    assert info.value.key == "home[2]"


def test_home_on_the_limits_is_accepted_and_round_trips(tmp_path, rig):
    data = rig_as_dict(rig)
    data["home"] = [180.0, 80.0, -150.0, 0]
    other = RigModel.from_dict(data)
    assert other.home_pose_deg == (180.0, 80.0, -150.0, 0.0)
    assert all(isinstance(a, float) for a in other.home_pose_deg)
    assert other != rig  # the home pose is part of the rig
    path = tmp_path / "lab_rig.toml"
    path.write_text(to_toml(rig_as_dict(other)))
    assert RigModel.load(path) == other
