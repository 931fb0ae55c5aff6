"""Scripted experts: a task-space waypoint plan per instruction type, served as a chunk source.

    >>> import numpy as np
    >>> from bicpo_wbc import sim
    >>> scene = sim.panda_tabletop()
    >>> scene.reset(np.random.default_rng(0))
    >>> expert = make_expert(scene, sim.sample_task(scene, np.random.default_rng(0)))
    >>> expert.alignment
    'handoff'

An expert is a `ChunkSource`: called with a `ChunkRequest` it returns the task-space chunk
(H, d_a) (layout of `controllers.task_space.task_space_layout`) that starts at the handoff. Map
the chunks with `ChunkIK(robot, IKConfig.for_robot(robot.spec)).mapper("task")`, seeded at
q_{r+k}. A new expert per instruction.

Modules: runtime (`Expert`, `ExpertConfig`: a plan of stages run as a chunk source), motion
(goals and the minimum-jerk motion toward them), plans (the stages the planners share: pick,
place, hold), panda and aloha (each suite's planners, one per instruction type).
"""

from bicpo_wbc.sim.experts import aloha, panda
from bicpo_wbc.sim.experts.runtime import Expert, ExpertConfig, ExpertError, Planner
from bicpo_wbc.sim.scenes import Scene
from bicpo_wbc.sim.tasks import Task

__all__ = ["PLANNERS", "Expert", "ExpertConfig", "ExpertError", "make_expert"]

#: The planner of each instruction type, per suite.
PLANNERS: dict[str, dict[str, Planner]] = {"panda": panda.PLANNERS, "aloha": aloha.PLANNERS}


def make_expert(scene: Scene, task: Task, config: ExpertConfig = ExpertConfig()) -> Expert:
    """The scripted expert for a task in a scene (a new one per instruction).

    Raises:
        ExpertError: no expert for the task's type in this suite.
    """
    if task.suite != scene.suite or task.kind not in PLANNERS[scene.suite]:
        raise ExpertError(f"no expert for {task.kind!r} in the {scene.suite} suite (task suite {task.suite!r})")
    return Expert(scene, task, PLANNERS[scene.suite][task.kind], config)
