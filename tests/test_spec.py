"""RobotSpec files and the robot registry."""

import numpy as np
import pytest

import robots
from robots import RobotSpec, RobotSpecError, UnknownRobotError


def test_available_robots_lists_panda_and_aloha():
    assert robots.available_robots() == ("aloha", "panda")


def test_unknown_robot_names_the_available_ones():
    with pytest.raises(UnknownRobotError, match="available robots: aloha, panda"):
        robots.load_robot("ur5")


def test_panda_spec_carries_franka_published_limits():
    spec = robots.robot_spec("panda")
    assert spec.n == 8
    assert spec.channel_names[-1] == "gripper"
    np.testing.assert_array_equal(spec.velocity_max[:7], [2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
    np.testing.assert_array_equal(spec.acceleration_max[:7], [15, 7.5, 10, 12.5, 15, 20, 20])
    np.testing.assert_array_equal(spec.jerk_max[:7], [7500, 3750, 5000, 6250, 7500, 10000, 10000])
    np.testing.assert_array_equal(spec.position_min[:7], [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
    assert spec.end_effectors[0].frame == "panda_hand_tcp"
    assert spec.servo_steps_per_cycle == 25


def test_aloha_spec_has_two_arms_of_seven_channels():
    spec = robots.robot_spec("aloha")
    assert spec.n == 14
    assert [e.frame for e in spec.end_effectors] == ["left/gripper", "right/gripper"]
    assert spec.channel_names[6] == "left/gripper" and spec.channel_names[13] == "right/gripper"
    assert np.all(spec.home >= spec.position_min) and np.all(spec.home <= spec.position_max)


def _write(tmp_path, text):
    path = tmp_path / "robot.toml"
    path.write_text(text)
    return path


_GOOD = """
name = "toy"
control_period = 0.02
servo_period = 0.002
[model]
format = "urdf"
path = "toy.urdf"
[[end_effector]]
name = "tip"
frame = "tip"
[[channel]]
name = "j1"
joints = ["j1"]
position = [-1.0, 1.0]
velocity = 1.0
acceleration = 5.0
jerk = 100.0
scale = 1.0
home = 0.0
"""


def test_a_valid_spec_file_parses(tmp_path):
    spec = RobotSpec.from_toml(_write(tmp_path, _GOOD))
    assert spec.n == 1 and spec.servo_steps_per_cycle == 10


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("position = [-1.0, 1.0]", "position = [1.0, -1.0]", "not increasing"),
        ("velocity = 1.0", "velocity = 0.0", "velocity limit 0.0"),
        ("home = 0.0", "home = 2.0", "home 2.0 is outside"),
        ("servo_period = 0.002", "servo_period = 0.003", "whole number of servo periods"),
        ('format = "urdf"', 'format = "sdf"', "format must be"),
        ("jerk = 100.0", "", "missing or malformed"),
    ],
)
def test_an_inconsistent_spec_names_the_field(tmp_path, old, new, message):
    with pytest.raises(RobotSpecError, match=message):
        RobotSpec.from_toml(_write(tmp_path, _GOOD.replace(old, new)))


def test_missing_and_malformed_files_name_the_file(tmp_path):
    with pytest.raises(RobotSpecError, match="not found"):
        RobotSpec.from_toml(tmp_path / "absent.toml")
    with pytest.raises(RobotSpecError, match="not valid TOML"):
        RobotSpec.from_toml(_write(tmp_path, "name = "))


_WORK_CELL = """
[table]
center = [0.5, 0.0, -0.02]
half_sizes = [0.6, 0.8, 0.02]
[[collision]]
name = "arm-table"
first = ["link2", "hand"]
second = ["table"]
"""


def test_the_work_cell_and_collision_groups_parse(tmp_path):
    spec = RobotSpec.from_toml(_write(tmp_path, _GOOD + _WORK_CELL))
    assert spec.table.center == (0.5, 0.0, -0.02) and spec.table.top == pytest.approx(0.0)
    (group,) = spec.collision_groups
    assert (group.name, group.first, group.second) == ("arm-table", ("link2", "hand"), ("table",))
    assert RobotSpec.from_toml(_write(tmp_path, _GOOD)).table is None


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("half_sizes = [0.6, 0.8, 0.02]", "half_sizes = [0.6, 0.0, 0.02]", "half sizes > 0"),
        ("center = [0.5, 0.0, -0.02]", "center = [0.5, 0.0]", "3 entries"),
        ('second = ["table"]', "second = []", "empty side"),
        ("[table]\ncenter = [0.5, 0.0, -0.02]\nhalf_sizes = [0.6, 0.8, 0.02]\n", "", "there is no \\[table\\]"),
        ('first = ["link2", "hand"]\n', "", "missing or malformed"),
    ],
)
def test_a_bad_work_cell_names_the_problem(tmp_path, old, new, message):
    text = _GOOD + _WORK_CELL.replace(old, new)
    with pytest.raises(RobotSpecError, match=message):
        RobotSpec.from_toml(_write(tmp_path, text))


def test_shipped_robots_declare_their_table_and_self_collision_groups():
    for name in robots.available_robots():
        spec = robots.robot_spec(name)
        assert spec.table is not None
        names = [g.name for g in spec.collision_groups]
        assert any("table" in g.second for g in spec.collision_groups)
        assert any("self" in n for n in names), names
