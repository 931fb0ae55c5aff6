"""MuJoCo tabletop scenes: a robot on a table with colored objects, lights and cameras.

A scene is built with MjSpec on top of `robot.mj_spec()` (the robot alone with its actuators) and
compiled once. The `Scene` object holds the MjModel/MjData, the robot's servo, and the objects by
name; `reset(rng)` lays the objects out at random and puts the robot at home.

Frames and units: world frame, z up, m, rad; the table top is the plane z = `table_height`.
Quaternions are MuJoCo's (w, x, y, z). Every object rests on the table in its own frame's
orientation (its z axis up) at height size[2] / 2 above the table top; reset turns it about z.

Physics: objects are free bodies moved only by contact (grasps hold by friction; nothing is ever
welded or teleported to a gripper, except by `set_pose`, which is for building test states).
Target pads are fixed mocap bodies without collision: only `reset` and `set_pose` move them.
The table's contacts use its own, lower friction (geom priority), so that pushed objects slide
instead of tipping over; object-object and object-finger contacts use the object friction.

Suites:
    "panda": the Franka Panda at the origin of a table; red, green, blue 4 cm blocks and target
        pads of the same colors in front of it (x forward, y to the robot's left).
    "aloha": the ALOHA bimanual robot (arms at x = -0.469 and +0.469 facing each other across
        the table); red, green, blue 3 cm cubes, a peg, a socket with a square hole, and two
        distractors between the arms.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

import robots
from bicpo_wbc.sim.errors import SceneError
from bicpo_wbc.sim.objects import ObjectSpec, add_object
from controllers.servo import MujocoServo
from robots.model import Robot
from robots.spec import TABLE_GEOM, TableSpec

@dataclass(frozen=True)
class GripperSpec:
    """A gripper of the robot.

    Attributes:
        name: "gripper" (Panda), or the arm, "left" or "right" (ALOHA).
        channel: the command channel that opens it (per-finger displacement, m).
        end_effector: the robot's end effector between its fingers (an `EndEffector.name`).
        fingers: the two finger body names.
        hand: every body of the hand, fingers included (what "touching the gripper" means).
    """

    name: str
    channel: str
    end_effector: str
    fingers: tuple[str, str]
    hand: tuple[str, ...]


@dataclass(frozen=True)
class Layout:
    """Where `reset` puts the objects: uniformly in a rectangle, footprints apart by `gap`.

    Attributes:
        x, y: (min, max) bounds of the object centers, m, world frame.
        gap: least clearance between the footprint circles of two objects, m.
        yaw: (min, max) of each object's random rotation about z, rad.
        max_tries: random draws per object before a layout is given up and started again.
        max_restarts: layouts started before reset raises SceneError.
    """

    x: tuple[float, float]
    y: tuple[float, float]
    gap: float
    yaw: tuple[float, float] = (-np.pi / 4, np.pi / 4)
    max_tries: int = 200
    max_restarts: int = 50


@dataclass(frozen=True)
class PandaTabletopConfig:
    """The Panda tabletop suite.

    Attributes:
        colors: colors of the blocks, and of a target pad each.
        block_size: cube side, m.
        block_mass: kg.
        pad_size: pad side, m.
        pad_thickness: m (the pad is visual only; blocks rest on the table).
        friction: sliding friction of the objects.
        table_friction: sliding friction of every contact with the table.
        table: the table box; None takes the robot spec's own `[table]`, which the IK checks by
            default (a scene with another table hands it to its IK as `Scene.table`).
        layout: the random layout of blocks and pads.
        workspace: (x_min, x_max, y_min, y_max) where instructions may take objects, m.
    """

    colors: tuple[str, ...] = ("red", "green", "blue")
    block_size: float = 0.04
    block_mass: float = 0.07
    pad_size: float = 0.08
    pad_thickness: float = 0.002
    friction: float = 1.5
    table_friction: float = 0.5
    table: TableSpec | None = None
    layout: Layout = field(default_factory=lambda: Layout(x=(0.35, 0.65), y=(-0.25, 0.25), gap=0.03))
    workspace: tuple[float, float, float, float] = (0.3, 0.75, -0.35, 0.35)


@dataclass(frozen=True)
class AlohaTabletopConfig:
    """The ALOHA tabletop suite.

    Attributes:
        colors: colors of the cubes.
        cube_size: cube side, m.
        cube_mass: kg.
        peg_size: (length, width, height) of the box peg lying on the table, m.
        peg_mass: kg.
        socket_size: outer (length, width, height) of the socket, m.
        socket_hole: side of its square hole, m.
        socket_mass: kg.
        distractors: further objects, not named by any instruction.
        friction: sliding friction of the objects.
        table_friction: sliding friction of every contact with the table.
        table: the table box; None takes the robot spec's own `[table]` (see PandaTabletopConfig).
        layout: the random layout of all objects.
        workspace: (x_min, x_max, y_min, y_max) where instructions may take objects, m.
    """

    colors: tuple[str, ...] = ("red", "green", "blue")
    cube_size: float = 0.03
    cube_mass: float = 0.05
    peg_size: tuple[float, float, float] = (0.08, 0.02, 0.02)
    peg_mass: float = 0.03
    socket_size: tuple[float, float, float] = (0.06, 0.06, 0.04)
    socket_hole: float = 0.026
    socket_mass: float = 0.1
    distractors: tuple[ObjectSpec, ...] = (
        ObjectSpec("yellow_cylinder", "cylinder", "yellow", (0.04, 0.04, 0.05), mass=0.05),
        ObjectSpec("purple_block", "block", "purple", (0.025, 0.025, 0.025), mass=0.03),
    )
    friction: float = 1.5
    table_friction: float = 0.5
    table: TableSpec | None = None
    layout: Layout = field(default_factory=lambda: Layout(x=(-0.2, 0.2), y=(-0.1, 0.15), gap=0.02))
    workspace: tuple[float, float, float, float] = (-0.3, 0.3, -0.2, 0.25)


def block_name(color: str) -> str:
    """Body name of the Panda suite's block of a color."""
    return f"{color}_block"


def pad_name(color: str) -> str:
    """Body name of the Panda suite's target pad of a color."""
    return f"{color}_pad"


def cube_name(color: str) -> str:
    """Body name of the ALOHA suite's cube of a color."""
    return f"{color}_cube"


@dataclass(frozen=True)
class SceneObject:
    """An object of a compiled scene.

    Attributes:
        spec: what it is.
        body: its body id.
        qpos: address of its free joint's 7 qpos (position, quaternion); -1 for a fixed object.
        dof: address of its free joint's 6 dofs; -1 for a fixed object.
        mocap: its mocap index; -1 for a movable object.
    """

    spec: ObjectSpec
    body: int
    qpos: int
    dof: int
    mocap: int


@dataclass(frozen=True)
class Gripper:
    """A gripper of a compiled scene.

    Attributes:
        spec: what it is.
        channel: index of its command channel.
        end_effector: index of its end effector in the robot's `fk` output.
        frame: that end effector's frame name (a MuJoCo site or body).
        fingers: the two finger body ids.
        hand: (k,) body ids of the hand.
    """

    spec: GripperSpec
    channel: int
    end_effector: int
    frame: str
    fingers: tuple[int, int]
    hand: np.ndarray


@dataclass(frozen=True)
class Poses:
    """Object poses at one instant.

    Attributes:
        names: (N,) object names, in the scene's object order.
        positions: (N, 3) body positions, m.
        quaternions: (N, 4) body orientations (w, x, y, z).
    """

    names: tuple[str, ...]
    positions: np.ndarray
    quaternions: np.ndarray

    def position(self, name: str) -> np.ndarray:
        """Position (3,) of the named object, m."""
        try:
            return self.positions[self.names.index(name)]
        except ValueError as exc:
            raise SceneError(f"no object named {name!r}; objects: {', '.join(self.names)}") from exc


class Scene:
    """A compiled tabletop scene with its robot, servo and objects.

    Build one with `panda_tabletop`, `aloha_tabletop` or `make_scene`.

    Attributes:
        suite: "panda" or "aloha".
        robot: the robot.
        model, data: the compiled MuJoCo model and its data.
        servo: the robot's servo in this model.
        objects: the objects, in token order.
        grippers: the robot's grippers.
        table: the table box (the geom `TABLE_GEOM`); pass it to `ChunkIK` so that the IK checks
            this table.
        layout: how `reset` lays the objects out.
        workspace: (x_min, x_max, y_min, y_max) where instructions may take objects, m.
        cameras: names of the model's cameras.
    """

    def __init__(
        self,
        suite: str,
        robot: Robot,
        spec: mujoco.MjSpec,
        objects: tuple[ObjectSpec, ...],
        grippers: tuple[GripperSpec, ...],
        table: TableSpec,
        layout: Layout,
        workspace: tuple[float, float, float, float],
    ):
        self.suite = suite
        self.robot = robot
        try:
            self.model = spec.compile()
        except ValueError as exc:
            raise SceneError(f"the {suite} scene does not compile: {exc}") from exc
        self.data = mujoco.MjData(self.model)
        self.servo = MujocoServo(robot, self.model, self.data)
        self.table = table
        self.layout = layout
        self.workspace = tuple(float(w) for w in workspace)
        self.objects = tuple(self._compile_object(o) for o in objects)
        self._by_name = {o.spec.name: o for o in self.objects}
        self.grippers = tuple(self._compile_gripper(g) for g in grippers)
        robot_bodies = [robot.mj_model.body(i).name for i in range(1, robot.mj_model.nbody)]
        self._robot_bodies = np.array([self._body_id(name) for name in robot_bodies], dtype=np.intp)
        self._object_bodies = np.array([o.body for o in self.objects], dtype=np.intp)
        self._table_geom = self.model.geom(TABLE_GEOM).id
        self.cameras = tuple(self.model.camera(i).name for i in range(self.model.ncam))
        mujoco.mj_forward(self.model, self.data)

    # ------------------------------------------------------------------------------ lookup

    def _body_id(self, name: str) -> int:
        bid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name)
        if bid < 0:
            raise SceneError(f"the {self.suite} scene has no body named {name!r}")
        return bid

    def _compile_object(self, spec: ObjectSpec) -> SceneObject:
        body = self._body_id(spec.name)
        if spec.movable:
            joint = self.model.body_jntadr[body]
            return SceneObject(spec, body, int(self.model.jnt_qposadr[joint]), int(self.model.jnt_dofadr[joint]), -1)
        return SceneObject(spec, body, -1, -1, int(self.model.body_mocapid[body]))

    def _compile_gripper(self, spec: GripperSpec) -> Gripper:
        try:
            channel = self.robot.spec.channel_names.index(spec.channel)
        except ValueError as exc:
            raise SceneError(f"gripper {spec.name!r}: the robot has no channel {spec.channel!r}") from exc
        end_effectors = [e.name for e in self.robot.spec.end_effectors]
        if spec.end_effector not in end_effectors:
            raise SceneError(f"gripper {spec.name!r}: the robot has no end effector {spec.end_effector!r}")
        end_effector = end_effectors.index(spec.end_effector)
        fingers = (self._body_id(spec.fingers[0]), self._body_id(spec.fingers[1]))
        hand = np.array([self._body_id(name) for name in spec.hand], dtype=np.intp)
        frame = self.robot.spec.end_effectors[end_effector].frame
        return Gripper(spec, channel, end_effector, frame, fingers, hand)

    @property
    def object_names(self) -> tuple[str, ...]:
        """Object names, in token order."""
        return tuple(o.spec.name for o in self.objects)

    def object(self, name: str) -> SceneObject:
        """The named object; SceneError lists the scene's objects when there is none."""
        try:
            return self._by_name[name]
        except KeyError as exc:
            raise SceneError(f"no object named {name!r}; objects: {', '.join(self.object_names)}") from exc

    def gripper(self, name: str) -> Gripper:
        """The named gripper ("gripper" on the Panda, "left" or "right" on ALOHA)."""
        for g in self.grippers:
            if g.spec.name == name:
                return g
        raise SceneError(f"no gripper named {name!r}; grippers: {', '.join(g.spec.name for g in self.grippers)}")

    # ------------------------------------------------------------------------------ poses

    def position(self, name: str) -> np.ndarray:
        """World position (3,) of the named object, m (as of the last forward or step)."""
        return self.data.xpos[self.object(name).body].copy()

    def rotation(self, name: str) -> np.ndarray:
        """World rotation matrix (3, 3) of the named object."""
        return self.data.xmat[self.object(name).body].reshape(3, 3).copy()

    def quaternion(self, name: str) -> np.ndarray:
        """World orientation (4,) of the named object, (w, x, y, z)."""
        return self.data.xquat[self.object(name).body].copy()

    def rest_height(self, name: str) -> float:
        """z of the named object's origin when it rests upright on the table, m."""
        return self.table_height + 0.5 * self.object(name).spec.size[2]

    def poses(self) -> Poses:
        """A snapshot of every object's pose."""
        bodies = self._object_bodies
        return Poses(self.object_names, self.data.xpos[bodies].copy(), self.data.xquat[bodies].copy())

    def set_pose(self, name: str, position: np.ndarray, quaternion: np.ndarray = (1.0, 0.0, 0.0, 0.0)) -> None:
        """Put the named object at a world pose, at rest, and update the kinematics and contacts.

        For building test and initial states only: during an episode objects move by physics.
        """
        self._place(self.object(name), position, quaternion)
        mujoco.mj_forward(self.model, self.data)

    def _place(self, obj: SceneObject, position: np.ndarray, quaternion: np.ndarray) -> None:
        name = obj.spec.name
        position = np.asarray(position, dtype=np.float64)
        quaternion = np.asarray(quaternion, dtype=np.float64)
        if position.shape != (3,) or not np.isfinite(position).all():
            raise SceneError(f"position of {name!r} must be finite, shape (3,), got {position}")
        norm = np.linalg.norm(quaternion) if quaternion.shape == (4,) else 0.0
        if not np.isfinite(norm) or norm < 1e-9:
            raise SceneError(f"quaternion of {name!r} must be a nonzero finite (4,) vector, got {quaternion}")
        quaternion = quaternion / norm
        if obj.mocap >= 0:
            self.data.mocap_pos[obj.mocap] = position
            self.data.mocap_quat[obj.mocap] = quaternion
        else:
            self.data.qpos[obj.qpos : obj.qpos + 3] = position
            self.data.qpos[obj.qpos + 3 : obj.qpos + 7] = quaternion
            self.data.qvel[obj.dof : obj.dof + 6] = 0.0

    # ------------------------------------------------------------------------------ contacts

    def _contact_bodies(self) -> np.ndarray:
        """(ncon, 2) body ids of the current contacts."""
        geoms = self.data.contact.geom[: self.data.ncon]
        return self.model.geom_bodyid[geoms]

    def _touching(self, body: int, others: np.ndarray) -> bool:
        pairs = self._contact_bodies()
        return bool(
            np.any((pairs[:, 0] == body) & np.isin(pairs[:, 1], others))
            or np.any((pairs[:, 1] == body) & np.isin(pairs[:, 0], others))
        )

    def touching_gripper(self, name: str, gripper: str) -> bool:
        """Whether the named object touches any body of the named gripper's hand."""
        return self._touching(self.object(name).body, self.gripper(gripper).hand)

    def touching_robot(self, name: str) -> bool:
        """Whether the named object touches any body of the robot."""
        return self._touching(self.object(name).body, self._robot_bodies)

    def grasped(self, name: str, gripper: str) -> bool:
        """Whether the named object is in contact with both fingers of the named gripper."""
        body, fingers = self.object(name).body, self.gripper(gripper).fingers
        return all(self._touching(body, np.array([finger])) for finger in fingers)

    def penetration(self) -> float:
        """The deepest penetration of any contact that involves an object, m (>= 0)."""
        n = self.data.ncon
        if n == 0:
            return 0.0
        pairs = self._contact_bodies()
        involved = np.isin(pairs, self._object_bodies).any(axis=1)
        depths = -self.data.contact.dist[:n][involved]
        return float(max(depths.max(initial=0.0), 0.0))

    @property
    def table_height(self) -> float:
        """z of the table top, m."""
        return self.table.top

    def robot_penetration(self) -> tuple[float, tuple[str, str] | None]:
        """The deepest penetration, m (>= 0), of the current contacts between the robot and itself
        or the robot and the table (MuJoCo's own collision detection, as last run by mj_forward or
        mj_collision), and the names of that contact's two geoms (body names for unnamed geoms),
        or None when there is no such contact."""
        n = self.data.ncon
        if n == 0:
            return 0.0, None
        geoms = self.data.contact.geom[:n]
        robot = np.isin(self.model.geom_bodyid[geoms], self._robot_bodies)
        table = geoms == self._table_geom
        involved = (robot[:, 0] & (robot[:, 1] | table[:, 1])) | (robot[:, 1] & table[:, 0])
        if not involved.any():
            return 0.0, None
        depths = np.where(involved, -self.data.contact.dist[:n], -np.inf)
        deepest = int(np.argmax(depths))
        if depths[deepest] <= 0:
            return 0.0, None
        names = tuple(
            self.model.geom(g).name or self.model.body(self.model.geom_bodyid[g]).name for g in geoms[deepest]
        )
        return float(depths[deepest]), names

    # ------------------------------------------------------------------------------ reset

    def reset(self, rng: np.random.Generator) -> None:
        """Lay the objects out at random, at rest, and put the robot at home, at rest.

        Args:
            rng: the random generator; the layout is a function of its state alone.

        Raises:
            SceneError: no layout with the required gaps was found.
        """
        layout = self._sample_layout(rng)
        mujoco.mj_resetData(self.model, self.data)
        for obj, (x, y, yaw) in zip(self.objects, layout):
            quaternion = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
            self._place(obj, np.array([x, y, self.rest_height(obj.spec.name)]), quaternion)
        self.servo.reset(self.robot.spec.home)  # and mj_forward

    def _sample_layout(self, rng: np.random.Generator) -> np.ndarray:
        """(N, 3) object (x, y, yaw): centers in the layout rectangle, footprints `gap` apart."""
        layout = self.layout
        radii = np.array([o.spec.footprint_radius for o in self.objects])
        for _ in range(layout.max_restarts):
            placed = np.zeros((len(self.objects), 3))
            for i in range(len(self.objects)):
                for _ in range(layout.max_tries):
                    xy = rng.uniform((layout.x[0], layout.y[0]), (layout.x[1], layout.y[1]))
                    distance = np.linalg.norm(placed[:i, :2] - xy, axis=1)
                    if np.all(distance >= radii[:i] + radii[i] + layout.gap):
                        placed[i] = (xy[0], xy[1], rng.uniform(*layout.yaw))
                        break
                else:
                    break
            else:
                return placed
        raise SceneError(
            f"the {self.suite} scene found no layout of {len(self.objects)} objects with gap {layout.gap} m "
            f"in x {layout.x}, y {layout.y} after {layout.max_restarts} attempts"
        )

    def __repr__(self) -> str:
        return f"Scene({self.suite!r}, objects={list(self.object_names)})"


# ---------------------------------------------------------------------------------- building

#: Height of the floor plane below the table top, m.
_FLOOR_DEPTH = 0.75



def _look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Quaternion (4,) of a camera at `eye` looking at `target`, `up` pointing up in its image
    (all in the parent body's frame)."""
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    rotation = np.column_stack([right, np.cross(right, forward), -forward])  # a camera looks along -z
    quaternion = np.zeros(4)
    mujoco.mju_mat2Quat(quaternion, rotation.ravel())
    return quaternion


def _work_cell(robot: Robot, table: TableSpec | None, friction: float) -> tuple[mujoco.MjSpec, TableSpec]:
    """The robot's work-cell spec (`Robot.workcell_spec`: the robot and the table geom the IK
    checks too), the table's look and contact parameters (they win: priority 1), and a floor
    plane below. Returns the spec and the table."""
    table = robot.spec.table if table is None else table
    spec = robot.workcell_spec(table)
    geom = spec.geom(TABLE_GEOM)
    geom.rgba = (0.62, 0.52, 0.42, 1.0)
    geom.friction = (friction, 0.005, 0.0001)
    geom.priority = 1
    top = table.top
    spec.worldbody.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, pos=(0.0, 0.0, top - _FLOOR_DEPTH), size=(3.0, 3.0, 0.1),
        rgba=(0.3, 0.32, 0.35, 1.0),
    )
    return spec, table


def _without_shadows(spec: mujoco.MjSpec) -> None:
    """Turn off shadows: on the CPU (EGL/Mesa) they make a frame many times slower."""
    for light in spec.lights:
        light.castshadow = False


def _add_camera(parent: mujoco.MjsBody, name: str, eye, target, up=(0.0, 0.0, 1.0), fovy: float = 45.0) -> None:
    eye, target, up = (np.asarray(v, dtype=float) for v in (eye, target, up))
    parent.add_camera(name=name, pos=eye, quat=_look_at(eye, target, up), fovy=fovy)


def panda_tabletop(config: PandaTabletopConfig = PandaTabletopConfig(), robot: Robot | None = None) -> Scene:
    """The Panda tabletop scene.

    The robot's base stands at the origin on the table (by default the robot's own: top z = 0,
    box center (0.45, 0, -0.02), half-sizes (0.6, 0.8, 0.02)). Objects: one block `<color>_block` and one pad `<color>_pad` per
    color. Cameras: "front" (across the table, looking at the robot and the workspace) and
    "wrist" (on the hand, looking along the fingers).
    """
    robot = robots.load_robot("panda") if robot is None else robot
    spec, table = _work_cell(robot, config.table, config.table_friction)
    spec.worldbody.add_light(
        name="sun", type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, pos=(0.0, 0.0, 2.0), dir=(0.2, 0.1, -1.0),
        diffuse=(0.7, 0.7, 0.7),
    )
    _without_shadows(spec)
    s = config.block_size
    objects = tuple(ObjectSpec(block_name(c), "block", c, (s, s, s), mass=config.block_mass) for c in config.colors)
    p = config.pad_size
    objects += tuple(
        ObjectSpec(pad_name(c), "pad", c, (p, p, config.pad_thickness), movable=False) for c in config.colors
    )
    for obj in objects:
        add_object(spec, obj, config.friction)
    _add_camera(spec.worldbody, "front", eye=(1.5, 0.0, 0.8), target=(0.35, 0.0, 0.15), fovy=50.0)
    # On the hand (its z axis along the fingers), 6 cm ahead, looking past the fingertips.
    _add_camera(
        spec.body("panda_hand"), "wrist", eye=(0.06, 0.0, 0.0), target=(0.0, 0.0, 0.2), up=(1.0, 0.0, 0.0), fovy=70.0
    )
    hand = ("panda_hand", "panda_leftfinger", "panda_rightfinger")
    grippers = (GripperSpec("gripper", "gripper", "tcp", ("panda_leftfinger", "panda_rightfinger"), hand),)
    return Scene(
        "panda", robot, spec, objects, grippers, table=table, layout=config.layout, workspace=config.workspace
    )


def aloha_tabletop(config: AlohaTabletopConfig = AlohaTabletopConfig(), robot: Robot | None = None) -> Scene:
    """The ALOHA tabletop scene.

    The table is by default the robot's own, the reference scene's box (center (0, 0, -0.1009),
    half-sizes (0.61, 0.37, 0.1); top at z = -0.0009). Objects: cubes `<color>_cube`, a box peg "peg" (long axis = its x axis),
    a socket "socket" (four walls around a square hole, open at the bottom: the table closes it),
    and the distractors. Cameras: the robot's own (teleoperator_pov, collaborator_pov,
    wrist_cam_left, wrist_cam_right) and "top", looking down on the table.
    """
    robot = robots.load_robot("aloha") if robot is None else robot
    spec, table = _work_cell(robot, config.table, config.table_friction)
    # The robot's file gives every body's inertia (inertiafromgeom="false"); the objects take
    # theirs from their geoms.
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_AUTO
    _without_shadows(spec)  # the robot's file brings two spot lights
    s = config.cube_size
    objects = tuple(ObjectSpec(cube_name(c), "block", c, (s, s, s), mass=config.cube_mass) for c in config.colors)
    objects += (
        ObjectSpec("peg", "peg", "orange", config.peg_size, mass=config.peg_mass),
        ObjectSpec("socket", "socket", "gray", config.socket_size, mass=config.socket_mass, hole=config.socket_hole),
    )
    objects += config.distractors
    for obj in objects:
        add_object(spec, obj, config.friction)
    _add_camera(spec.worldbody, "top", eye=(0.0, -0.35, 1.1), target=(0.0, 0.02, 0.0), fovy=55.0)
    grippers = tuple(
        GripperSpec(
            arm,
            f"{arm}/gripper",
            arm,
            (f"{arm}/left_finger_link", f"{arm}/right_finger_link"),
            (f"{arm}/gripper_base", f"{arm}/left_finger_link", f"{arm}/right_finger_link"),
        )
        for arm in ("left", "right")
    )
    return Scene(
        "aloha", robot, spec, objects, grippers, table=table, layout=config.layout, workspace=config.workspace
    )


def make_scene(suite: str, robot: Robot | None = None) -> Scene:
    """The default scene of a suite, "panda" or "aloha"."""
    builders = {"panda": panda_tabletop, "aloha": aloha_tabletop}
    if suite not in builders:
        raise SceneError(f"unknown suite {suite!r}; suites: {', '.join(builders)}")
    return builders[suite](robot=robot)
