"""The Panda suite's planners: pick up, place on a pad, stack, put next to, push (and slide,
a push toward or away from the robot), one arm, fingers down (m, rad).
"""

from __future__ import annotations

import numpy as np

from bicpo_wbc.sim.experts.motion import ArmGoal, Goal
from bicpo_wbc.sim.experts.plans import aligned_yaw, hold, pick, place_stages, resting_center, top_height, with_arm
from bicpo_wbc.sim.experts.runtime import Expert, Planner, Stage


def _panda_pick_up(expert: Expert) -> tuple[Stage, ...]:
    return (*pick(expert, expert.task.target, 0), hold())


def _panda_place_on_pad(expert: Expert) -> tuple[Stage, ...]:
    task, scene = expert.task, expert.scene
    where = lambda: resting_center(expert, task.target, scene.position(task.destination))
    return (*pick(expert, task.target, 0), *place_stages(expert, task.target, 0, where), hold())


def _panda_stack(expert: Expert) -> tuple[Stage, ...]:
    task, scene = expert.task, expert.scene
    def where() -> np.ndarray:
        return resting_center(expert, task.target, scene.position(task.destination), top_height(expert, task.destination))

    yaw = aligned_yaw(expert, task.target, task.destination, 0)
    return (*pick(expert, task.target, 0), *place_stages(expert, task.target, 0, where, yaw), hold())


def _panda_next_to(expert: Expert) -> tuple[Stage, ...]:
    task = expert.task
    side = _BesideChoice(expert, task.target, task.destination)
    where = lambda: resting_center(expert, task.target, side.point())
    return (*pick(expert, task.target, 0), *place_stages(expert, task.target, 0, where, side.hand_yaw), hold())


class _BesideChoice:
    """Where "next to" puts the block: `ExpertConfig.next_to_distance` from the other block's
    center, on the side the block comes from if that side is free (else the nearest free
    direction, 30 deg steps), the fingers opening across that direction. Chosen once, the first
    time the transport asks."""

    def __init__(self, expert: Expert, name: str, other: str):
        self.expert, self.name, self.other = expert, name, other
        self._direction: np.ndarray | None = None

    def _choose(self) -> np.ndarray:
        expert, scene = self.expert, self.expert.scene
        here, there = scene.position(self.name)[:2], scene.position(self.other)[:2]
        away = here - there
        base = np.arctan2(away[1], away[0]) if np.linalg.norm(away) > 1e-6 else np.pi / 2
        x_min, x_max, y_min, y_max = scene.workspace
        obstacles = [
            (scene.position(o.spec.name)[:2], o.spec.footprint_radius)
            for o in scene.objects
            if o.spec.movable and o.spec.name not in (self.name, self.other)
        ]
        distance, half = expert.config.next_to_distance, scene.object(self.name).spec.footprint_radius
        for turn in np.radians([0, 30, -30, 60, -60, 90, -90, 120, -120, 150, -150, 180]):
            u = np.array([np.cos(base + turn), np.sin(base + turn)])
            point = there + distance * u
            inside = x_min + half <= point[0] <= x_max - half and y_min + half <= point[1] <= y_max - half
            # the block and its open fingers (0.06 m to either side, across u) keep clear
            across = 0.06 * np.array([-u[1], u[0]])
            spots = (point, point + across, point - across)
            free = all(np.linalg.norm(f - c) >= r + half for f in spots for c, r in obstacles)
            if inside and free:
                return u
        return np.array([np.cos(base), np.sin(base)])

    def point(self) -> np.ndarray:
        """(2,) the block's center xy when placed."""
        if self._direction is None:
            self._direction = self._choose()
        return self.expert.scene.position(self.other)[:2] + self.expert.config.next_to_distance * self._direction

    def hand_yaw(self, entry_yaw: float) -> float:
        """The hand yaw closest to the entry's that opens the fingers across the placing direction."""
        point = np.array([*self.point(), 0.0])
        facing = float(np.arctan2(self._direction[1], self._direction[0]))
        return self.expert.choose_yaw(facing, np.pi, entry_yaw, point)


def _panda_push(expert: Expert) -> tuple[Stage, ...]:
    """Closed fingers behind the block at push height, push along the direction, back off, retreat.
    The fingertips' wide face (normal: the hand's x axis) faces the push direction whatever the
    block's yaw: a block met at a corner turns until a face lies flat on them, then slides
    straight (a hand turned parallel to a skewed face let the block slip sideways along it)."""
    task, scene, config, geometry = expert.task, expert.scene, expert.config, expert.geometry
    name, direction = task.target, np.array([*task.direction, 0.0])
    size = np.asarray(scene.object(name).spec.size)
    closed = expert.closed[0]

    heading = float(np.arctan2(direction[1], direction[0]))
    block = scene.position(name)
    rotation = expert.down(expert.choose_yaw(heading, np.pi, expert.natural_yaw(0, block), block))

    def behind(entry: Goal, above: float) -> Goal:
        block = scene.rotation(name)
        reach = 0.5 * (size[0] * abs(direction @ block[:, 0]) + size[1] * abs(direction @ block[:, 1]))
        pusher = sum(h * abs(direction @ rotation[:, i]) for i, h in enumerate(geometry.pusher))
        start = scene.position(name) - direction * (reach + pusher + config.push_clearance)
        start[2] = scene.rest_height(name) + geometry.grasp_height + above
        return with_arm(entry, 0, ArmGoal(start, rotation, closed))

    def pushed(entry: Goal) -> Goal:
        travel = config.push_clearance + config.push_distance
        return with_arm(entry, 0, entry[0].moved(direction * travel))

    over = lambda: expert.in_column(0, behind((), 0.0)[0], config.approach_height)
    return (
        Stage("approach", lambda entry: behind(entry, config.approach_height), skip=over),
        Stage("descend", lambda entry: behind(entry, 0.0), speed=config.fine_speed),
        Stage("push", pushed, speed=config.push_speed),
        Stage("back off", lambda entry: with_arm(entry, 0, entry[0].moved(-0.015 * direction)), speed=config.fine_speed),
        Stage("retreat", lambda entry: with_arm(entry, 0, entry[0].moved((0.0, 0.0, config.approach_height)))),
        hold(),
    )


#: The planner of each Panda instruction type.
PLANNERS: dict[str, Planner] = {
    "pick_up": _panda_pick_up,
    "place_on_pad": _panda_place_on_pad,
    "stack": _panda_stack,
    "push": _panda_push,
    "slide": _panda_push,
    "next_to": _panda_next_to,
}
