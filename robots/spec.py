"""RobotSpec: what a robot is to the controller, read from one TOML file per robot.

A robot is driven through *command channels*: one position per channel per control cycle. A
channel drives one model joint, or several joints that move together (a gripper whose second
finger mirrors the first). Limits, channel scales and the home configuration are per channel.

The same file describes the robot's work cell and what must never touch: the table it works at
(`[table]`, a box; the simulated scene and the IK's collision model are both built from it) and
the checked collision pairs (`[[collision]]`, groups of geoms or bodies, the table named by
`TABLE_GEOM`), and the robot's own settings of the IK (`[ik]`, fields of `controllers.ik.IKConfig`),
so adding a robot edits no controller code.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from robots.errors import RobotSpecError

#: Absolute slack on position limits (rad or m) for round-off: targets, servo states and
#: trajectories within it of a limit count as inside. Ruckig's profiles for vanishing moves at a
#: limit overshoot it by round-off of about 1e-9 (a recorded case in tests/test_timing.py), so
#: the slack sits two orders above that and still far below any encoder's resolution.
POSITION_SLACK = 1e-7

#: Name of the table geom in every model built from a spec with a table (scene and IK alike).
TABLE_GEOM = "table"

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib


@dataclass(frozen=True)
class Channel:
    """One command channel.

    Attributes:
        name: channel name, unique within the robot.
        joints: the model joints this channel positions (all at the same value).
        position: (min, max) position limits in rad (revolute) or m (prismatic).
        velocity, acceleration, jerk: symmetric limits, rad/s, rad/s^2, rad/s^3 (or m/...).
        scale: the channel's weight on the diagonal of W in the continuation costs.
        home: home position.
    """

    name: str
    joints: tuple[str, ...]
    position: tuple[float, float]
    velocity: float
    acceleration: float
    jerk: float
    scale: float
    home: float


@dataclass(frozen=True)
class EndEffector:
    """A named end-effector frame of the kinematic model."""

    name: str
    frame: str


@dataclass(frozen=True)
class TableSpec:
    """The table the arms work at: an axis-aligned box in the world frame.

    Attributes:
        center: (3,) box center, m.
        half_sizes: (3,) box half sizes along x, y, z, m (all > 0).
    """

    center: tuple[float, float, float]
    half_sizes: tuple[float, float, float]

    def __post_init__(self):
        center = np.asarray(self.center, dtype=np.float64)
        half = np.asarray(self.half_sizes, dtype=np.float64)
        if center.shape != (3,) or half.shape != (3,):
            raise RobotSpecError(
                f"table center {self.center} and half_sizes {self.half_sizes} must have 3 entries each"
            )
        if not (np.isfinite(center).all() and np.isfinite(half).all() and (half > 0).all()):
            raise RobotSpecError(
                f"table needs a finite center and finite half sizes > 0, got {self.center}, {self.half_sizes}"
            )
        object.__setattr__(self, "center", tuple(float(x) for x in center))
        object.__setattr__(self, "half_sizes", tuple(float(x) for x in half))

    @property
    def top(self) -> float:
        """Height of the table top, m."""
        return self.center[2] + self.half_sizes[2]


@dataclass(frozen=True)
class CollisionGroup:
    """Checked collision pairs: every geom of `first` against every geom of `second`.

    An entry names a geom, or a body (then all of its collision geoms, those with contype or
    conaffinity set); `TABLE_GEOM` names the table. Pairs that cannot collide by construction
    (geoms welded together, on parent and child bodies) are dropped where the pairs are built.

    Attributes:
        name: what the group checks, e.g. "arm-table" or "self".
        first, second: geom or body names.
    """

    name: str
    first: tuple[str, ...]
    second: tuple[str, ...]


@dataclass(frozen=True)
class RobotSpec:
    """Everything the controller needs to know about a robot, in command order.

    Arrays are numpy float64 of shape (n,), n = number of command channels.
    """

    name: str
    control_period: float
    servo_period: float
    model: dict
    end_effectors: tuple[EndEffector, ...]
    channels: tuple[Channel, ...]
    source: Path
    table: TableSpec | None = None
    collision_groups: tuple[CollisionGroup, ...] = ()
    ik: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        """Number of command channels."""
        return len(self.channels)

    @property
    def channel_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.channels)

    @property
    def position_min(self) -> np.ndarray:
        return np.array([c.position[0] for c in self.channels])

    @property
    def position_max(self) -> np.ndarray:
        return np.array([c.position[1] for c in self.channels])

    @property
    def velocity_max(self) -> np.ndarray:
        return np.array([c.velocity for c in self.channels])

    @property
    def acceleration_max(self) -> np.ndarray:
        return np.array([c.acceleration for c in self.channels])

    @property
    def jerk_max(self) -> np.ndarray:
        return np.array([c.jerk for c in self.channels])

    @property
    def channel_scales(self) -> np.ndarray:
        """Diagonal of W, shape (n,)."""
        return np.array([c.scale for c in self.channels])

    @property
    def home(self) -> np.ndarray:
        return np.array([c.home for c in self.channels])

    @property
    def servo_steps_per_cycle(self) -> int:
        """Servo ticks in one control period."""
        return int(round(self.control_period / self.servo_period))

    def outside_limits(self, q: np.ndarray, slack: float = 0.0) -> np.ndarray:
        """Mask (n,) of the channels of q (n,) beyond their position limits by more than `slack`."""
        return (q < self.position_min - slack) | (q > self.position_max + slack)

    def describe_outside(self, q: np.ndarray, mask: np.ndarray) -> str:
        """The masked channels of q (n,) and their limits, with every digit of the value (the
        shortest repr that reads back the same float) and the excess beyond the nearer limit,
        e.g. "joint1=2.8973001 not in [-2.8973, 2.8973] (1.0e-07 above)"."""
        parts = []
        for i in np.flatnonzero(mask):
            low, high, value = float(self.position_min[i]), float(self.position_max[i]), float(q[i])
            excess = f"{value - high:.1e} above" if value > high else f"{low - value:.1e} below"
            parts.append(f"{self.channel_names[i]}={value!r} not in [{low!r}, {high!r}] ({excess})")
        return "; ".join(parts)

    @classmethod
    def from_toml(cls, path: str | Path) -> "RobotSpec":
        """Read and validate a robot spec file.

        Raises:
            RobotSpecError: the file is missing, malformed, or inconsistent; the message names
                the file and the offending field.
        """
        path = Path(path)
        try:
            raw = tomllib.loads(path.read_text())
        except FileNotFoundError as exc:
            raise RobotSpecError(f"{path}: robot spec file not found") from exc
        except tomllib.TOMLDecodeError as exc:
            raise RobotSpecError(f"{path}: not valid TOML ({exc})") from exc
        try:
            channels = tuple(
                Channel(
                    name=str(c["name"]),
                    joints=tuple(str(j) for j in c["joints"]),
                    position=(float(c["position"][0]), float(c["position"][1])),
                    velocity=float(c["velocity"]),
                    acceleration=float(c["acceleration"]),
                    jerk=float(c["jerk"]),
                    scale=float(c["scale"]),
                    home=float(c["home"]),
                )
                for c in raw["channel"]
            )
            end_effectors = tuple(
                EndEffector(name=str(e["name"]), frame=str(e["frame"])) for e in raw["end_effector"]
            )
            table = raw.get("table")
            if table is not None:
                table = TableSpec(center=tuple(table["center"]), half_sizes=tuple(table["half_sizes"]))
            collision_groups = tuple(
                CollisionGroup(
                    name=str(g["name"]),
                    first=tuple(str(x) for x in g["first"]),
                    second=tuple(str(x) for x in g["second"]),
                )
                for g in raw.get("collision", ())
            )
            spec = cls(
                name=str(raw["name"]),
                control_period=float(raw["control_period"]),
                servo_period=float(raw["servo_period"]),
                model=dict(raw["model"]),
                end_effectors=end_effectors,
                channels=channels,
                source=path,
                table=table,
                collision_groups=collision_groups,
                ik=dict(raw.get("ik", {})),
            )
        except RobotSpecError as exc:
            raise RobotSpecError(f"{path}: {exc}") from exc
        except (KeyError, IndexError, TypeError, ValueError) as exc:
            raise RobotSpecError(f"{path}: missing or malformed field ({exc!r})") from exc
        spec._validate()
        return spec

    def _validate(self) -> None:
        where = self.source
        if not self.channels:
            raise RobotSpecError(f"{where}: no [[channel]] entries")
        if len(set(self.channel_names)) != self.n:
            raise RobotSpecError(f"{where}: duplicate channel names in {self.channel_names}")
        for c in self.channels:
            if not c.joints:
                raise RobotSpecError(f"{where}: channel {c.name!r} drives no joint")
            if not c.position[0] < c.position[1]:
                raise RobotSpecError(f"{where}: channel {c.name!r} position limits {c.position} are not increasing")
            for field in ("velocity", "acceleration", "jerk"):
                value = getattr(c, field)
                if not (np.isfinite(value) and value > 0):
                    raise RobotSpecError(f"{where}: channel {c.name!r} {field} limit {value} must be finite and > 0")
            if not (np.isfinite(c.scale) and c.scale >= 0):
                raise RobotSpecError(f"{where}: channel {c.name!r} scale {c.scale} must be finite and >= 0")
            if not c.position[0] <= c.home <= c.position[1]:
                raise RobotSpecError(f"{where}: channel {c.name!r} home {c.home} is outside {c.position}")
        if not self.end_effectors:
            raise RobotSpecError(f"{where}: no [[end_effector]] entries")
        if not (0 < self.servo_period <= self.control_period):
            raise RobotSpecError(
                f"{where}: need 0 < servo_period <= control_period, got {self.servo_period}, {self.control_period}"
            )
        ratio = self.control_period / self.servo_period
        if abs(ratio - round(ratio)) > 1e-9:
            raise RobotSpecError(
                f"{where}: control_period {self.control_period} s is not a whole number of servo periods "
                f"({self.servo_period} s)"
            )
        for group in self.collision_groups:
            if not group.first or not group.second:
                raise RobotSpecError(f"{where}: collision group {group.name!r} has an empty side")
            if TABLE_GEOM in group.first + group.second and self.table is None:
                raise RobotSpecError(
                    f"{where}: collision group {group.name!r} names the table, but there is no [table]"
                )
        if self.model.get("format") not in ("urdf", "mjcf"):
            raise RobotSpecError(f"{where}: [model] format must be 'urdf' or 'mjcf', got {self.model.get('format')!r}")
