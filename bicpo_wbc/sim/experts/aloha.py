"""The ALOHA suite's planners: hand a cube over between the arms, stack a cube (one arm, or
relayed from one arm to the other through the table), insert the peg into the socket (m, rad).

Which arm acts follows from where the objects are: an arm reaches the table from above within
`ALOHA_REACH` of its base; the grippers are "pitch first" (`HandGeometry.pitch_first`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from bicpo_wbc.sim.experts.motion import ArmGoal, Goal, rz, wrap
from bicpo_wbc.sim.experts.plans import (
    aligned_yaw,
    hold,
    pick,
    pick_stages,
    place_stages,
    resting_center,
    top_height,
    with_arm,
)
from bicpo_wbc.sim.experts.runtime import Expert, Planner, Stage


#: How far from its base's vertical axis an ALOHA arm reaches an object on the table from above,
#: m: 0.1 m past the table's center line straight ahead (the figure of the task suite's handover
#: preconditions), less to the sides.
ALOHA_REACH = 0.57
#: Height of the cube's center at a handover, m; it happens midway between the arms' bases.
HANDOVER_HEIGHT = 0.2
#: How much shallower than a table grasp the receiver holds the cube, m: at the same depth the two
#: grippers' finger capsules would come within the IK's minimum distance as it closes (the IK then
#: holds the gripper open); 1 cm shallower, the grip slips once the giver lets go.
RECEIVE_SHALLOWER = 0.003
#: How far a relay spot may lie off the table's center line, m: as far as an arm that inserts may
#: hold the peg upright toward its own side (INSERT_NEAR).
RELAY_OFFSET = 0.05
#: Gap kept between the footprints of a relayed object on its spot and of the other objects, m.
RELAY_CLEARANCE = 0.03
#: The receiver's rotation in the giver's frame: its fingers point back at the giver (-x) and
#: close along the giver's z axis, on the two faces the giver's fingers leave free.
_RECEIVING = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])


def _side(expert: Expert, arm: int) -> float:
    """-1 for the arm standing at -x (left), +1 for the one at +x (right)."""
    return float(np.sign(expert.robot.fk(expert.robot.spec.home)[arm][0, 3]))


def _reaches(expert: Expert, arm: int, xy: np.ndarray) -> bool:
    """The arm reaches a point of the table from above (within ALOHA_REACH of its base)."""
    return float(np.linalg.norm(np.asarray(xy)[:2] - expert.bases[arm, :2])) <= ALOHA_REACH


def _nearest_arms(expert: Expert, position: np.ndarray) -> list[int]:
    """The arms that reach `position` from above, nearest first (all arms if none does)."""
    arms = sorted(range(len(expert.grippers)), key=lambda a: float(np.linalg.norm(expert.bases[a, :2] - position[:2])))
    return [a for a in arms if _reaches(expert, a, position)] or arms


def _holder(expert: Expert, name: str) -> int | None:
    """The arm that holds the object, or None."""
    return next((a for a in range(len(expert.grippers)) if expert.held(name, a)), None)


def _facing(expert: Expert, arm: int, position: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) of a horizontal ALOHA gripper at `position` (3,) pointing away from its
    arm's base (its natural yaw there), fingers side by side."""
    return rz(expert.natural_yaw(arm, position))


def _facing_goal(expert: Expert, arm: int, local: np.ndarray, center: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position (3,), rotation (3, 3)) of a horizontal gripper that holds a point at `local` (3,)
    in its frame at world `center` (3,), pointing away from its base (a fixed point: the
    pointing depends on where the gripper ends up)."""
    position = center - local
    for _ in range(3):
        rotation = _facing(expert, arm, position)
        position = center - rotation @ local
    return position, rotation


def _turn_back(expert: Expert, arm: int) -> Stage:
    """Pitch-first robots: a fingers-down hand turns back to the natural yaw at its position
    before it pitches up (a hand that is not fingers down keeps its rotation)."""

    def goal(entry: Goal) -> Goal:
        target = entry[arm]
        fingers_down = target.rotation @ expert.geometry.down.T
        if abs(fingers_down[2, 2] - 1.0) > 1e-3:
            return entry
        rotation = expert.down(expert.natural_yaw(arm, target.position))
        return with_arm(entry, arm, ArmGoal(target.position, rotation, target.gripper))

    return Stage("turn back", goal)


def _free_spot(expert: Expert, name: str) -> np.ndarray:
    """A table point where one arm leaves the object for the other (xy, m), its footprint
    RELAY_CLEARANCE clear of the other objects': on the center line (x = 0), closest to the
    object's y; when the center line has none, the point within RELAY_OFFSET of it whose larger
    distance to the two arms' bases is least; else the center line's point closest to the
    object's y."""
    scene = expert.scene
    radius = scene.object(name).spec.footprint_radius
    others = [
        (scene.position(o.spec.name)[:2], o.spec.footprint_radius)
        for o in scene.objects
        if o.spec.movable and o.spec.name != name
    ]
    y_min, y_max = scene.workspace[2] + radius, scene.workspace[3] - radius
    ys = sorted(np.linspace(y_min, y_max, 41), key=lambda y: abs(y - scene.position(name)[1]))
    center = [np.array([0.0, y]) for y in ys]
    beside = [np.array([x, y]) for x in np.linspace(-RELAY_OFFSET, RELAY_OFFSET, 11) if x != 0.0 for y in ys]
    beside.sort(key=lambda xy: float(np.max(np.linalg.norm(expert.bases[:, :2] - xy, axis=1))))
    for xy in center + beside:
        clear = all(np.linalg.norm(xy - c) >= r + radius + RELAY_CLEARANCE for c, r in others)
        if clear and all(_reaches(expert, a, xy) for a in range(len(expert.grippers))):
            return xy
    return center[0]


def _relay(
    expert: Expert, name: str, giver: int, taker: int, grasp_height: float | None = None, toward_top: float = 0.0
) -> list[Stage]:
    """Hand an object from one arm to the other through the table: the giver picks it (unless it
    holds it already) and puts it on a free spot (`_free_spot`); it goes back home while the taker
    comes to pick it there."""
    spot: dict[str, np.ndarray] = {}

    def where() -> np.ndarray:
        if "xy" not in spot:
            spot["xy"] = _free_spot(expert, name)
        return resting_center(expert, name, spot["xy"])

    taker_pick = pick_stages(expert, name, taker, grasp_height, toward_top)
    approach = taker_pick[0]
    # the giver goes home while the taker approaches the spot
    both = Stage("home and approach", lambda entry: approach.goal(with_arm(entry, giver, expert.home[giver])))
    placed = [
        *pick(expert, name, giver, grasp_height),
        *place_stages(expert, name, giver, where),
        _turn_back(expert, giver),
    ]
    return [*placed, both, *taker_pick[1:]]


def _aloha_stack(expert: Expert) -> tuple[Stage, ...]:
    """One arm stacks when it reaches both cubes (the nearer to the cube, or the one holding it);
    otherwise the arm that reaches the cube relays it to the one that reaches the base."""
    task, scene = expert.task, expert.scene
    top, base = task.target, task.destination
    where = lambda: resting_center(expert, top, scene.position(base), top_height(expert, base))
    holder = _holder(expert, top)
    reach_base = [a for a in range(len(expert.grippers)) if _reaches(expert, a, scene.position(base))]
    fetch = [holder] if holder is not None else _nearest_arms(expert, scene.position(top))
    both = [a for a in fetch if a in reach_base]
    if both:
        arm = both[0]
        stages = pick(expert, top, arm)
    else:
        giver, arm = fetch[0], 1 - fetch[0]
        stages = _relay(expert, top, giver, arm)
    yaw = aligned_yaw(expert, top, base, arm)
    return (*stages, *place_stages(expert, top, arm, where, yaw), hold())


def _aloha_handover(expert: Expert) -> tuple[Stage, ...]:
    """The giver picks the cube top-down (unless it holds it), lifts it and presents it midway
    between the arms, its gripper horizontal, pointing at the receiver; the receiver comes in
    along the giver's fingers, its own turned across them (they close on the two faces the
    giver's leave free), closes, the giver opens, backs off and goes home."""
    task, config = expert.task, expert.config
    name = task.target
    giver = next(a for a, g in enumerate(expert.grippers) if g.spec.name == task.giver)
    receiver = next(a for a, g in enumerate(expert.grippers) if g.spec.name == task.receiver)
    point = np.array([*expert.bases[:, :2].mean(axis=0), HANDOVER_HEIGHT])
    height = expert.geometry.grasp_height
    held_by_giver = lambda: expert.held(name, giver)
    def present(entry: Goal) -> Goal:
        position, rotation = _facing_goal(expert, giver, expert.in_hand(name, giver)[0], point)
        goal = with_arm(entry, giver, ArmGoal(position, rotation, expert.closed[giver]))
        return with_arm(goal, receiver, _receiving(expert.open[receiver], point, rotation, config.approach_height))

    def _receiving(gripper: float, cube: np.ndarray, giver_rotation: np.ndarray, back: float) -> ArmGoal:
        rotation = giver_rotation @ _RECEIVING
        return ArmGoal(cube - rotation[:, 0] * (height + RECEIVE_SHALLOWER + back), rotation, gripper)

    def take(entry: Goal) -> Goal:
        cube = expert.scene.position(name)
        return with_arm(entry, receiver, _receiving(expert.open[receiver], cube, entry[giver].rotation, 0.0))

    def release(entry: Goal) -> Goal:
        # The receiver stops squeezing meanwhile: the IK sees its fingers where they are commanded,
        # through the cube and near the giver's, and would hold both arms, the giver's opening too.
        squeezed = float(expert.scene.servo.state.command[expert.grippers[receiver].channel])
        goal = with_arm(entry, giver, entry[giver].moved(gripper=expert.open[giver]))
        return with_arm(goal, receiver, entry[receiver].moved(gripper=squeezed))

    def back_off(entry: Goal) -> Goal:
        goal = with_arm(entry, receiver, entry[receiver].moved(gripper=expert.closed[receiver]))
        return with_arm(goal, giver, entry[giver].moved(entry[giver].rotation[:, 0] * -config.approach_height))

    return (
        *pick(expert, name, giver),
        _turn_back(expert, giver),
        Stage("present", present, requires=held_by_giver),
        Stage("take", take, requires=held_by_giver, speed=config.fine_speed),
        Stage(
            "grasp",
            lambda entry: with_arm(entry, receiver, entry[receiver].moved(gripper=expert.closed[receiver])),
            gate=expert.closed_on(name, receiver),
            requires=held_by_giver,
        ),
        Stage("release", release),
        Stage("back off", back_off, speed=config.fine_speed),
        Stage("home", lambda entry: with_arm(entry, giver, expert.home[giver].moved(gripper=expert.open[giver]))),
        hold(),
    )


def _peg_pose(expert: Expert, arm: int, end: np.ndarray, twist: bool) -> ArmGoal:
    """The held peg vertical, its lower end at `end` (3,); the gripper near horizontal at its
    natural yaw, and with `twist` turned about the peg so that its square section lies parallel
    to the socket's hole (a turn about the vertical that pitch-first arms make only once upright,
    their wrist bent)."""
    scene = expert.scene
    length = scene.object("peg").spec.size[0]
    local, turn = expert.in_hand("peg", arm)
    axis = turn[:, 0] * np.sign(turn[:, 0] @ -local)  # along the peg, toward the grip: up
    facing = _facing(expert, arm, end)
    rotation = _align(facing @ axis, np.array([0.0, 0.0, 1.0])) @ facing
    if twist:
        across = rotation @ turn[:, 1]
        rotation = rz(wrap(expert.object_yaw("socket") - np.arctan2(across[1], across[0]), np.pi / 2)) @ rotation
    lower = local - 0.5 * length * axis
    return ArmGoal(end - rotation @ lower, rotation, expert.closed[arm])


def _lowered(expert: Expert, arm: int, entry: ArmGoal, end: np.ndarray) -> ArmGoal:
    """The gripper's goal, its rotation kept from `entry`, that moves the held peg's lower end
    (where it is now) to `end` (3,): the measured error of the end is added to where the servo
    has the gripper now (re-deriving the rotation from the peg's tilt in the grip instead would
    chase the peg as it pivots between the fingers)."""
    scene = expert.scene
    ends = scene.position("peg") + np.outer((-0.5, 0.5), scene.rotation("peg")[:, 0]) * scene.object("peg").spec.size[0]
    lower = ends[np.argmin(ends[:, 2])]
    commanded = expert.robot.fk(scene.servo.state.q)[arm][:3, 3]
    return ArmGoal(commanded + end - lower, entry.rotation, entry.gripper)


def _align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation (3, 3) that turns unit vector a onto unit vector b."""
    axis = np.cross(a, b)
    angle = np.arctan2(np.linalg.norm(axis), a @ b)
    if np.linalg.norm(axis) < 1e-12:
        return np.eye(3)
    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()


def _joint_paced(expert: Expert, arm: int, fraction: float, steps: int = 24) -> Callable[[Goal, Goal], float]:
    """A stage's `min_duration`: the time in which the arm's joints follow its move with peak
    speeds within `fraction` of v_max. The joint path is tracked by Newton steps of the arm's
    Jacobian (J dq = [dp; dtheta], the world position and rotation-vector errors of its end
    effector) through the move's poses at `steps` equal time steps of its minimum-jerk profile
    s(u) = 10 u^3 - 15 u^4 + 6 u^5, from the arm's configuration now. Near the straight wrist a
    small turn about the vertical needs a large forearm roll, most of it where the turn starts."""
    robot = expert.robot
    channels = list(expert.layout.arms[arm].arm_channels)
    v_max = robot.spec.velocity_max[channels]
    low, high = robot.spec.position_min[channels], robot.spec.position_max[channels]

    def track(q: np.ndarray, position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
        """q (n,) after one Newton step of the arm's channels toward the pose."""
        pose = robot.fk(q)[arm]
        turn = Rotation.from_matrix(rotation @ pose[:3, :3].T).as_rotvec()
        error = np.concatenate([position - pose[:3, 3], turn])
        dq = np.linalg.lstsq(robot.jacobians(q)[arm][:, channels], error)[0]
        q = q.copy()
        q[channels] = np.clip(q[channels] + dq, low, high)
        return q

    def duration(start: Goal, goal: Goal) -> float:
        s, g = start[arm], goal[arm]
        q = expert.scene.servo.state.q
        for _ in range(5):  # to the move's start pose
            q = track(q, s.position, s.rotation)
        turn = Rotation.from_matrix(g.rotation @ s.rotation.T).as_rotvec()
        u = np.linspace(0.0, 1.0, steps + 1)
        path = []
        for x in u**3 * (10 - 15 * u + 6 * u**2):
            rotation = Rotation.from_rotvec(x * turn).as_matrix() @ s.rotation
            q = track(q, s.position + x * (g.position - s.position), rotation)
            path.append(q[channels])
        return float(np.max(np.abs(np.diff(path, axis=0)) * steps / (fraction * v_max)))

    return duration


def _insert_arm(expert: Expert, peg: np.ndarray, socket: np.ndarray) -> tuple[int, int | None]:
    """(the arm that inserts, the arm that first relays the peg to it through the table, or None).

    The inserting arm holds the peg upright above the socket, its gripper horizontal, which it
    cannot do closer than INSERT_NEAR to its own side of the table; it takes the peg itself when
    it reaches it from above (the nearer arm, if both can)."""
    arms = range(len(expert.grippers))
    inserts = [a for a in arms if _side(expert, a) * socket[0] <= INSERT_NEAR]
    holder = _holder(expert, "peg")
    if holder is not None:
        return (holder, None) if holder in inserts else (1 - holder, holder)
    direct = [a for a in _nearest_arms(expert, peg) if a in inserts and _reaches(expert, a, peg)]
    if direct:
        return direct[0], None
    return inserts[0], 1 - inserts[0]


#: Peak joint speed of the twist, as a fraction of each joint's v_max (`_joint_paced`).
TWIST_JOINT_SPEED = 0.25
#: The peg hangs in a two-point grip and swings after a move: it is lowered into the hole once it
#: hangs within this angle of the vertical, rad.
PEG_SETTLED = np.radians(3.0)
#: How far an arm's upright peg may be from the table's center line toward its own base, m
#: (the gripper horizontal there needs room to fold the arm).
INSERT_NEAR = 0.05


def _aloha_insert(expert: Expert) -> tuple[Stage, ...]:
    """An arm grasps the peg top-down across its width, 2 cm from the end that turns up (after a
    relay through the table if the other arm reaches the peg), lifts it, turns it upright in
    place (gripper horizontal), carries it above the socket, twists it parallel to the hole (no
    faster than its joints turn at TWIST_JOINT_SPEED, `_joint_paced`), waits for it to hang
    still (PEG_SETTLED), lowers it in, lets go and retreats."""
    scene, config = expert.scene, expert.config
    arm, relay = _insert_arm(expert, scene.position("peg"), scene.position("socket"))
    size = scene.object("socket").spec.size
    rim = lambda: scene.position("socket")[2] + 0.5 * size[2]
    hole = lambda depth: np.array([*scene.position("socket")[:2], rim() - depth])
    held = lambda: expert.held("peg", arm)
    carried = lambda: expert.carried("peg", arm)
    height = expert.geometry.peg_grasp_height
    if relay is None:
        picking = pick(expert, "peg", arm, height, toward_top=0.02)
    else:
        picking = _relay(expert, "peg", relay, arm, height, toward_top=0.02)

    def upright(entry: Goal) -> Goal:
        here = entry[arm].position
        return with_arm(entry, arm, _peg_pose(expert, arm, np.array([here[0], here[1], hole(-0.03)[2]]), False))

    return (
        *picking,
        _turn_back(expert, arm),
        Stage("upright", upright, requires=carried),
        Stage("over", lambda entry: with_arm(entry, arm, _peg_pose(expert, arm, hole(-0.03), False)), requires=carried),
        Stage(
            "twist",
            lambda entry: with_arm(entry, arm, _peg_pose(expert, arm, hole(-0.03), True)),
            gate=lambda: abs(scene.rotation("peg")[2, 0]) >= np.cos(PEG_SETTLED),
            requires=carried,
            min_duration=_joint_paced(expert, arm, TWIST_JOINT_SPEED),
        ),
        Stage(
            "insert",
            lambda entry: with_arm(entry, arm, _lowered(expert, arm, entry[arm], hole(0.018))),
            requires=held,
            speed=config.fine_speed,
        ),
        Stage("release", lambda entry: with_arm(entry, arm, entry[arm].moved(gripper=expert.open[arm]))),
        Stage("retreat", lambda entry: with_arm(entry, arm, entry[arm].moved((0.0, 0.0, config.approach_height)))),
        hold(),
    )


#: The planner of each ALOHA instruction type.
PLANNERS: dict[str, Planner] = {"handover": _aloha_handover, "insert": _aloha_insert, "stack": _aloha_stack}
