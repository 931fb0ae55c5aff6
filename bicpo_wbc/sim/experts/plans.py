"""Plan primitives the planners share: pick an object (approach, descend, grasp, lift), place a
held one (transport, lower, release, retreat), hold, and the places and yaws they aim at.

Each returns stages (`bicpo_wbc.sim.experts.runtime.Stage`) whose goals read the scene when
called, so that a plan follows the objects as they move (m, rad).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np

from bicpo_wbc.sim.experts.motion import ArmGoal, Goal
from bicpo_wbc.sim.experts.runtime import Expert, Stage


def with_arm(goal: Goal, arm: int, target: ArmGoal) -> Goal:
    """The goal with one arm's target replaced."""
    return goal[:arm] + (target,) + goal[arm + 1 :]


def pick_stages(
    expert: Expert, name: str, arm: int, grasp_height: float | None = None, toward_top: float = 0.0
) -> list[Stage]:
    """Approach above the object (gripper opening), descend, close (gate), lift.

    The grasp is `toward_top` (m) off the object's center along the fingers-down frame's z axis
    (ALOHA: the end of a peg that points up once the gripper turns horizontal)."""
    config, scene = expert.config, expert.scene
    height = expert.geometry.grasp_height if grasp_height is None else grasp_height

    def pose(above: float, yaw: Callable[[np.ndarray], float]) -> ArmGoal:
        center = scene.position(name)
        rotation = expert.down(yaw(center))
        position = np.array([center[0], center[1], scene.rest_height(name) + height + above])
        position[:2] += toward_top * rotation[:2, 2]
        return ArmGoal(position, rotation, expert.open[arm])

    def grasp(entry: Goal, above: float, yaw: Callable[[np.ndarray], float]) -> Goal:
        return with_arm(entry, arm, pose(above, yaw))

    aligned = lambda center: expert.grasp_yaw(name, arm)
    over = lambda: expert.in_column(arm, pose(0.0, aligned), config.approach_height)
    if expert.geometry.pitch_first:
        natural = lambda center: expert.natural_yaw(arm, center)
        approach = [
            Stage("approach", lambda entry: grasp(entry, config.approach_height, natural), skip=over),
            Stage("align", lambda entry: grasp(entry, config.approach_height, aligned), skip=over),
        ]
    else:
        approach = [Stage("approach", lambda entry: grasp(entry, config.approach_height, aligned), skip=over)]
    return [
        *approach,
        Stage("descend", lambda entry: grasp(entry, 0.0, aligned), speed=config.fine_speed),
        Stage(
            "grasp",
            lambda entry: with_arm(entry, arm, entry[arm].moved(gripper=expert.closed[arm])),
            gate=expert.closed_on(name, arm),
        ),
        Stage(
            "lift",
            lambda entry: with_arm(entry, arm, entry[arm].moved((0.0, 0.0, config.lift_height))),
            requires=lambda: expert.held(name, arm),
            speed=config.fine_speed,
        ),
    ]


def pick(
    expert: Expert, name: str, arm: int, grasp_height: float | None = None, toward_top: float = 0.0
) -> list[Stage]:
    """`pick_stages`, skipped at the plan's start when the arm already holds the object (its
    approach also when the arm is in the column above the grasp)."""
    held = lambda: expert.held(name, arm)

    def skip(stage: Stage) -> Callable[[], bool]:
        return held if stage.skip is None else lambda: held() or stage.skip()

    stages = pick_stages(expert, name, arm, grasp_height, toward_top)
    return [replace(s, skip=skip(s)) for s in stages]


def _carried(expert: Expert, name: str, arm: int, entry: Goal, center: np.ndarray, yaw: float) -> Goal:
    """The goal that puts the held object's center at `center` (3,), fingers down at hand yaw `yaw`."""
    local, _ = expert.in_hand(name, arm)
    rotation = expert.down(yaw)
    return with_arm(entry, arm, ArmGoal(center - rotation @ local, rotation, expert.closed[arm]))


def _keep_yaw(entry_yaw: float) -> float:
    return entry_yaw


def place_stages(
    expert: Expert,
    name: str,
    arm: int,
    where: Callable[[], np.ndarray],
    hand_yaw: Callable[[float], float] = _keep_yaw,
) -> list[Stage]:
    """Carry the held object above `where()` (its resting center (3,)), lower it, release, retreat
    (the carry skipped at a plan's start when the arm holds the object in the column above its
    placing pose already).

    `hand_yaw` maps the hand's yaw at the stage's entry to the yaw it places at (a function of
    things that stay put while the object is carried, so that recomputing it is stable)."""
    config = expert.config
    held = lambda: expert.held(name, arm)
    carried = lambda: expert.carried(name, arm)

    def over(entry: Goal, above: float) -> Goal:
        yaw = hand_yaw(expert.hand_yaw(entry[arm].rotation))
        return _carried(expert, name, arm, entry, where() + (0.0, 0.0, above), yaw)

    # held and already in the column above the placing pose: lower from there
    lowering = lambda: held() and expert.in_column(arm, over(expert.measured(), config.place_drop)[arm],
                                                   config.lift_height, gripper=False)  # fmt: skip
    return [
        Stage("transport", lambda entry: over(entry, config.lift_height), requires=carried, skip=lowering),
        Stage("lower", lambda entry: over(entry, config.place_drop), requires=held, speed=config.fine_speed),
        Stage("release", lambda entry: with_arm(entry, arm, entry[arm].moved(gripper=expert.open[arm]))),
        Stage(
            "retreat",
            lambda entry: with_arm(entry, arm, entry[arm].moved((0.0, 0.0, config.approach_height))),
            speed=config.fine_speed,
        ),
    ]


def hold() -> Stage:
    return Stage("hold", lambda entry: entry)


def resting_center(expert: Expert, name: str, xy: np.ndarray, support: float | None = None) -> np.ndarray:
    """Where the object's center rests at xy: on the table, or on a surface at height `support`."""
    half = 0.5 * expert.scene.object(name).spec.size[2]
    z = expert.scene.rest_height(name) if support is None else support + half
    return np.array([xy[0], xy[1], z])


def top_height(expert: Expert, name: str) -> float:
    """Height of the object's top face, m (upright objects)."""
    return float(expert.scene.position(name)[2] + 0.5 * expert.scene.object(name).spec.size[2])


def aligned_yaw(expert: Expert, top: str, base: str, arm: int) -> Callable[[float], float]:
    """Hand yaw that turns the held block `top` parallel to `base` (modulo 90 deg), closest to the
    entry yaw; from the block's yaw in the hand, which stays put while it is held."""

    def hand_yaw(entry_yaw: float) -> float:
        in_hand = expert.object_yaw(top) - expert.hand_yaw(expert.tcp(arm)[:3, :3])
        return expert.choose_yaw(expert.object_yaw(base) - in_hand, np.pi / 2, entry_yaw, expert.scene.position(base))

    return hand_yaw
