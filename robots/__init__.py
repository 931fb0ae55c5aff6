"""What a robot is: command channels, limits and frames (RobotSpec), and its models (Robot).

    >>> import robots
    >>> robot = robots.load_robot("panda")
    >>> robot.fk(robot.spec.home).shape
    (1, 4, 4)
"""

from pathlib import Path

from robots.errors import ConfigurationError, RobotError, RobotSpecError, UnknownRobotError
from robots.model import JointIndices, Robot, mujoco_frame_pose
from robots.spec import TABLE_GEOM, Channel, CollisionGroup, EndEffector, RobotSpec, TableSpec

_ROBOTS_DIR = Path(__file__).parent


def available_robots() -> tuple[str, ...]:
    """Names of the robots the package ships (each a folder with a robot.toml)."""
    return tuple(sorted(p.parent.name for p in _ROBOTS_DIR.glob("*/robot.toml")))


def robot_spec(name: str) -> RobotSpec:
    """The RobotSpec of a shipped robot; raises UnknownRobotError listing the available ones."""
    if name not in available_robots():
        raise UnknownRobotError(f"unknown robot {name!r}; available robots: {', '.join(available_robots())}")
    return RobotSpec.from_toml(_ROBOTS_DIR / name / "robot.toml")


def load_robot(name: str) -> Robot:
    """Build the Robot (Pinocchio and MuJoCo models) of a shipped robot by name."""
    return Robot(robot_spec(name))


__all__ = [
    "Channel",
    "CollisionGroup",
    "ConfigurationError",
    "EndEffector",
    "JointIndices",
    "Robot",
    "RobotError",
    "RobotSpec",
    "RobotSpecError",
    "TABLE_GEOM",
    "TableSpec",
    "UnknownRobotError",
    "available_robots",
    "load_robot",
    "mujoco_frame_pose",
    "robot_spec",
]
