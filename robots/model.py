"""Robot: one description, two models (Pinocchio for kinematics, MuJoCo for physics).

The Pinocchio model answers kinematic questions (forward kinematics, Jacobians) for the rollout
and the IK layer; the MuJoCo spec is the physical robot that scenes attach objects to. Both are
built from the same file, so their kinematics agree (tests hold them to 1e-9 m).

Configurations on this API are *channel vectors*: shape (n,), one value per command channel, in
the order of the RobotSpec. A channel that drives several joints (a mirrored finger) sets them all.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin

from robots.errors import ConfigurationError, RobotSpecError
from robots.spec import POSITION_SLACK, TABLE_GEOM, RobotSpec, TableSpec


def example_robot_data_dir() -> Path:
    """The robots/ folder that the installed example-robot-data distribution ships."""
    try:
        dist = metadata.distribution("example-robot-data")
    except metadata.PackageNotFoundError as exc:
        raise RobotSpecError("the example-robot-data package is not installed") from exc
    return Path(dist.locate_file("cmeel.prefix/share/example-robot-data/robots"))


def _urdf_for_mujoco(urdf_path: Path) -> str:
    """The URDF text with the MuJoCo compiler settings that make it load (see DESIGN.md).

    `package://` mesh paths are stripped to file names found in the collision mesh folder, the
    .dae visuals are discarded, and fixed links stay bodies so that every frame keeps its name.
    """
    text = urdf_path.read_text()
    mesh_dir = urdf_path.parent.parent / "meshes" / "collision"
    compiler = (
        f'<mujoco><compiler meshdir="{mesh_dir}" strippath="true" discardvisual="true" '
        f'fusestatic="false" balanceinertia="true"/></mujoco>'
    )
    start = text.find("<robot")
    end = text.find(">", start)
    if start < 0 or end < 0:
        raise RobotSpecError(f"{urdf_path}: no <robot> element")
    return text[: end + 1] + compiler + text[end + 1 :]


@dataclass(frozen=True)
class JointIndices:
    """Where a robot's channel joints live in a compiled MuJoCo model.

    Attributes:
        qpos: (m,) qpos addresses of every channel joint (m >= n: mirrored joints included).
        dof: (m,) dof addresses of the same joints.
        channel: (m,) the channel index each joint belongs to.
        primary_qpos: (n,) the qpos address of each channel's first joint.
        primary_dof: (n,) the dof address of each channel's first joint.
        actuator: (n,) the actuator id that drives each channel.
    """

    qpos: np.ndarray
    dof: np.ndarray
    channel: np.ndarray
    primary_qpos: np.ndarray
    primary_dof: np.ndarray
    actuator: np.ndarray


class Robot:
    """A robot built from its RobotSpec: Pinocchio model, MuJoCo spec, and kinematics.

    Args:
        spec: the robot spec (see `robots.load_robot`).
    """

    def __init__(self, spec: RobotSpec):
        self.spec = spec
        self._limits = (spec.position_min, spec.position_max)  # (n,) each
        # the limits that kinematics accept, widened by POSITION_SLACK
        self._slack_limits = (spec.position_min - POSITION_SLACK, spec.position_max + POSITION_SLACK)
        self._description = self._resolve_description()
        self.pin_model = self._build_pinocchio()
        self.pin_data = self.pin_model.createData()
        self._selection = self._channel_selection()  # (nq, n)
        self._channel_of_q = self._selection.argmax(axis=1)  # (nq,): S @ q == q[_channel_of_q]
        self._ee_frame_ids = self._frame_ids()
        self.mj_model = self.mj_spec().compile()
        self.mj_indices = self.joint_indices(self.mj_model)

    # ----------------------------------------------------------------------------- building

    def _resolve_description(self) -> Path:
        model = self.spec.model
        if model["format"] == "urdf" and "example_robot_data" in model:
            path = example_robot_data_dir() / model["example_robot_data"]
        elif "path" in model:
            path = self.spec.source.parent / model["path"]
        else:
            raise RobotSpecError(f"{self.spec.source}: [model] needs 'path' or 'example_robot_data'")
        if not path.is_file():
            raise RobotSpecError(f"{self.spec.source}: model description {path} not found")
        return path

    def _build_pinocchio(self) -> pin.Model:
        if self.spec.model["format"] == "urdf":
            return pin.buildModelFromUrdf(str(self._description))
        return pin.buildModelFromMJCF(str(self._description))

    def _channel_selection(self) -> np.ndarray:
        """Matrix S (nq, n) with q_pinocchio = S @ q_channels (nq = nv: 1-dof joints only), each
        joint driven by one channel (a row holds a single 1)."""
        model = self.pin_model
        if model.nq != model.nv:
            raise RobotSpecError(f"{self.spec.source}: only 1-dof joints are supported (nq={model.nq}, nv={model.nv})")
        selection = np.zeros((model.nq, self.spec.n))
        for c, channel in enumerate(self.spec.channels):
            for joint in channel.joints:
                if not model.existJointName(joint):
                    raise RobotSpecError(f"{self.spec.source}: channel {channel.name!r} names unknown joint {joint!r}")
                row = model.joints[model.getJointId(joint)].idx_q
                if selection[row].any():
                    raise RobotSpecError(f"{self.spec.source}: joint {joint!r} is named by two channels")
                selection[row, c] = 1.0
        unused = [model.names[j] for j in range(1, model.njoints) if not selection[model.joints[j].idx_q].any()]
        if unused:
            raise RobotSpecError(f"{self.spec.source}: joints {unused} are driven by no channel")
        return selection

    def _frame_ids(self) -> list[int]:
        ids = []
        for ee in self.spec.end_effectors:
            if not self.pin_model.existFrame(ee.frame):
                raise RobotSpecError(f"{self.spec.source}: end-effector frame {ee.frame!r} not in the model")
            ids.append(self.pin_model.getFrameId(ee.frame))
        return ids

    def mj_spec(self) -> mujoco.MjSpec:
        """A fresh MuJoCo spec of the robot alone, with one position actuator per channel.

        Scenes attach tables and objects to it. Physics options: the servo period as time step,
        implicit-in-velocity integration, elliptic friction cones with impratio 10.
        """
        if self.spec.model["format"] == "urdf":
            spec = mujoco.MjSpec.from_string(_urdf_for_mujoco(self._description))
            self._add_urdf_actuators(spec)
        else:
            spec = mujoco.MjSpec.from_file(str(self._description))
        spec.option.timestep = self.spec.servo_period
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
        spec.option.impratio = 10.0
        return spec

    def workcell_spec(self, table: TableSpec | None = None) -> mujoco.MjSpec:
        """`mj_spec` with the work cell added: the table (default the spec's own `[table]`) as a
        world box geom named `TABLE_GEOM`. The simulated scene and the IK's collision model are
        both built from this, so they agree on every geom the IK checks.

        Raises:
            RobotSpecError: no table given and the spec has none.
        """
        table = self.spec.table if table is None else table
        if table is None:
            raise RobotSpecError(f"{self.spec.source}: no [table] in the robot spec and none given")
        spec = self.mj_spec()
        spec.worldbody.add_geom(
            name=TABLE_GEOM, type=mujoco.mjtGeom.mjGEOM_BOX, pos=list(table.center), size=list(table.half_sizes)
        )
        return spec

    #: solref and solimp of the mirrored-finger equality: stiff, so that the passive finger is
    #: not pushed back under the grip (MuJoCo's default 0.02 s let a 15 g finger yield 2 cm).
    MIRROR_SOLREF = (0.004, 1.0)
    MIRROR_SOLIMP = (0.99, 0.999, 0.001, 0.5, 2.0)

    def _add_urdf_actuators(self, spec: mujoco.MjSpec) -> None:
        """Position actuators and armature from the [model] table (URDF carries neither)."""
        model = self.spec.model
        try:
            kp, kv = model["actuator_kp"], model["actuator_kv"]
            force = model["actuator_force"]
            armature = model.get("armature", [0.0] * self.spec.n)
        except KeyError as exc:
            raise RobotSpecError(f"{self.spec.source}: [model] needs {exc.args[0]!r} for a URDF robot") from exc
        for field, values in (("actuator_kp", kp), ("actuator_kv", kv), ("actuator_force", force), ("armature", armature)):
            if len(values) != self.spec.n:
                raise RobotSpecError(f"{self.spec.source}: [model] {field} has {len(values)} values, expected {self.spec.n}")
        for equality in spec.equalities:  # the URDF's mimic joints
            equality.solref = np.array(self.MIRROR_SOLREF)
            equality.solimp = np.array(self.MIRROR_SOLIMP)
        for c, channel in enumerate(self.spec.channels):
            for joint in channel.joints:
                spec.joint(joint).armature = float(armature[c])
            actuator = spec.add_actuator(name=channel.name, target=channel.joints[0])
            actuator.trntype = mujoco.mjtTrn.mjTRN_JOINT
            actuator.set_to_position(kp=float(kp[c]), kv=float(kv[c]))
            # The servo leads the setpoint by (kv / kp) v_ref: leave room for it at the limits.
            lead = float(kv[c]) / float(kp[c]) * channel.velocity
            actuator.ctrlrange = np.array([channel.position[0] - lead, channel.position[1] + lead])
            actuator.ctrllimited = True
            actuator.forcerange = np.array([-float(force[c]), float(force[c])])
            actuator.forcelimited = True

    # ----------------------------------------------------------------------------- indices

    def joint_indices(self, model: mujoco.MjModel) -> JointIndices:
        """Addresses of this robot's channel joints and actuators in a compiled MuJoCo model.

        The model may be a scene that contains the robot (prefix-free names). Raises
        RobotSpecError when a joint or a channel's actuator is missing.
        """
        qpos, dof, channel_of = [], [], []
        primary_qpos, primary_dof, actuator = [], [], []
        for c, channel in enumerate(self.spec.channels):
            for j, joint in enumerate(channel.joints):
                jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)
                if jid < 0:
                    raise RobotSpecError(f"MuJoCo model has no joint {joint!r} (channel {channel.name!r})")
                qpos.append(model.jnt_qposadr[jid])
                dof.append(model.jnt_dofadr[jid])
                channel_of.append(c)
                if j == 0:
                    primary_qpos.append(model.jnt_qposadr[jid])
                    primary_dof.append(model.jnt_dofadr[jid])
            aid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, channel.name)
            if aid < 0:
                raise RobotSpecError(f"MuJoCo model has no actuator named {channel.name!r}")
            actuator.append(aid)
        as_int = lambda values: np.asarray(values, dtype=np.intp)  # noqa: E731
        return JointIndices(
            as_int(qpos), as_int(dof), as_int(channel_of), as_int(primary_qpos), as_int(primary_dof), as_int(actuator)
        )

    # ----------------------------------------------------------------------------- kinematics

    def check_configuration(self, q: np.ndarray, *, name: str = "q", tolerance: float = 0.0) -> np.ndarray:
        """Return q as float64 (n,), or raise ConfigurationError naming the problem."""
        q = np.asarray(q, dtype=np.float64)
        low, high = self._limits
        if q.shape == low.shape and ((q >= low - tolerance) & (q <= high + tolerance)).all():
            return q  # the common case in one comparison (NaN never passes it)
        if q.shape != (self.spec.n,):
            raise ConfigurationError(f"{name} has shape {q.shape}, expected ({self.spec.n},) for {self.spec.name}")
        if not np.all(np.isfinite(q)):
            raise ConfigurationError(f"{name} has non-finite entries at channels {np.flatnonzero(~np.isfinite(q)).tolist()}")
        outside = self.spec.outside_limits(q, tolerance)
        if outside.any():
            raise ConfigurationError(f"{name} outside the position limits: {self.spec.describe_outside(q, outside)}")
        return q

    def to_model_configuration(self, q: np.ndarray) -> np.ndarray:
        """Channel vector (n,) -> Pinocchio configuration (nq,): S @ q, each joint its channel's value."""
        return np.asarray(q, dtype=np.float64)[self._channel_of_q]

    def channel_jacobian_map(self) -> np.ndarray:
        """S (nv, n): model velocities from channel velocities; J_channel = J_model @ S."""
        return self._selection

    def fk(self, q: np.ndarray) -> np.ndarray:
        """World poses of the end-effector frames, shape (n_ee, 4, 4), homogeneous, in m."""
        q = self.check_configuration(q, tolerance=POSITION_SLACK)
        pin.framesForwardKinematics(self.pin_model, self.pin_data, self.to_model_configuration(q))
        return np.stack([self.pin_data.oMf[f].homogeneous for f in self._ee_frame_ids])

    def fk_velocity(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """End-effector spatial velocities, shape (n_ee, 6): linear (m/s) then angular (rad/s),
        expressed in the world-aligned frame at each end effector."""
        return self.fk_with_velocity(q, v)[1]

    def fk_with_velocity(self, q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`fk` and `fk_velocity` from one kinematics pass: (n_ee, 4, 4) and (n_ee, 6)."""
        q = np.asarray(q, dtype=np.float64)
        low, high = self._slack_limits
        if not (q.shape == low.shape and ((q >= low) & (q <= high)).all()):  # NaN never passes
            q = self.check_configuration(q, tolerance=POSITION_SLACK)  # raises, naming the problem
        model, data = self.pin_model, self.pin_data
        pin.forwardKinematics(model, data, q[self._channel_of_q], np.asarray(v, dtype=np.float64)[self._channel_of_q])
        frame = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        poses = np.array([pin.updateFramePlacement(model, data, f).homogeneous for f in self._ee_frame_ids])
        velocities = np.array([pin.getFrameVelocity(model, data, f, frame).vector for f in self._ee_frame_ids])
        return poses, velocities

    def jacobians(self, q: np.ndarray) -> np.ndarray:
        """End-effector Jacobians w.r.t. channel velocities, shape (n_ee, 6, n).

        Rows: linear then angular velocity, in the world-aligned frame at each end effector.
        """
        q = self.check_configuration(q, tolerance=POSITION_SLACK)
        pin.computeJointJacobians(self.pin_model, self.pin_data, self.to_model_configuration(q))
        pin.updateFramePlacements(self.pin_model, self.pin_data)
        frame = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        return np.stack(
            [pin.getFrameJacobian(self.pin_model, self.pin_data, f, frame) @ self._selection for f in self._ee_frame_ids]
        )

    def random_configuration(self, rng: np.random.Generator, margin: float = 0.0) -> np.ndarray:
        """A uniformly random channel vector (n,) within the limits, each range shrunk by the
        fraction `margin` (0 <= margin < 0.5) of its width on both sides."""
        if not 0.0 <= margin < 0.5:
            raise ValueError(f"margin {margin} must be in [0, 0.5)")
        width = self.spec.position_max - self.spec.position_min
        return rng.uniform(self.spec.position_min + margin * width, self.spec.position_max - margin * width)

    def __repr__(self) -> str:
        return f"Robot({self.spec.name!r}, channels={self.spec.n}, end_effectors={[e.name for e in self.spec.end_effectors]})"


def mujoco_frame_pose(model: mujoco.MjModel, data: mujoco.MjData, frame: str) -> np.ndarray:
    """World pose (4, 4) of a site or body named `frame` after mj_kinematics/mj_forward."""
    pose = np.eye(4)
    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, frame)
    if sid >= 0:
        pose[:3, :3] = data.site_xmat[sid].reshape(3, 3)
        pose[:3, 3] = data.site_xpos[sid]
        return pose
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, frame)
    if bid < 0:
        raise RobotSpecError(f"MuJoCo model has no site or body named {frame!r}")
    pose[:3, :3] = data.xmat[bid].reshape(3, 3)
    pose[:3, 3] = data.xpos[bid]
    return pose
