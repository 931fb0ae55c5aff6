"""MuJoCo task suites: tabletop scenes, instructions with success predicates, observations.

    >>> import numpy as np
    >>> from bicpo_wbc import sim
    >>> scene = sim.panda_tabletop()
    >>> scene.reset(np.random.default_rng(0))
    >>> chain = sim.sample_chain(scene, np.random.default_rng(0), length=5)
    >>> start = scene.poses()
    >>> chain[0].success(scene, start)
    False
    >>> sim.observe(scene).objects.shape
    (8, 24)

Modules: objects (what an object is), scenes (the two tabletop suites), predicates (geometric
success tests), symbolic (the state chains reason in), tasks (instructions, sampling),
observations (proprioception and object tokens), render (RGB frames; needs MUJOCO_GL=egl on a
machine without a display), experts (scripted task-space experts, one per instruction type).

The public names below are re-exported here and imported on first use, so that importing one
module (`bicpo_wbc.sim.scenes`, say) does not import them all (the experts bring in mink and
scipy, the scenes MuJoCo).
"""

from importlib import import_module

_EXPORTS = {
    "RenderError": "bicpo_wbc.sim.errors",
    "SceneError": "bicpo_wbc.sim.errors",
    "SimError": "bicpo_wbc.sim.errors",
    "TaskError": "bicpo_wbc.sim.errors",
    "Expert": "bicpo_wbc.sim.experts",
    "ExpertConfig": "bicpo_wbc.sim.experts",
    "ExpertError": "bicpo_wbc.sim.experts",
    "make_expert": "bicpo_wbc.sim.experts",
    "CATEGORIES": "bicpo_wbc.sim.objects",
    "COLORS": "bicpo_wbc.sim.objects",
    "ObjectSpec": "bicpo_wbc.sim.objects",
    "MAX_OBJECTS": "bicpo_wbc.sim.observations",
    "TOKEN_DIM": "bicpo_wbc.sim.observations",
    "TOKEN_LAYOUT": "bicpo_wbc.sim.observations",
    "object_tokens": "bicpo_wbc.sim.observations",
    "observe": "bicpo_wbc.sim.observations",
    "scene_observer": "bicpo_wbc.sim.observations",
    "SceneRenderer": "bicpo_wbc.sim.render",
    "AlohaTabletopConfig": "bicpo_wbc.sim.scenes",
    "Gripper": "bicpo_wbc.sim.scenes",
    "GripperSpec": "bicpo_wbc.sim.scenes",
    "Layout": "bicpo_wbc.sim.scenes",
    "PandaTabletopConfig": "bicpo_wbc.sim.scenes",
    "Poses": "bicpo_wbc.sim.scenes",
    "Scene": "bicpo_wbc.sim.scenes",
    "SceneObject": "bicpo_wbc.sim.scenes",
    "aloha_tabletop": "bicpo_wbc.sim.scenes",
    "block_name": "bicpo_wbc.sim.scenes",
    "cube_name": "bicpo_wbc.sim.scenes",
    "make_scene": "bicpo_wbc.sim.scenes",
    "pad_name": "bicpo_wbc.sim.scenes",
    "panda_tabletop": "bicpo_wbc.sim.scenes",
    "TABLE": "bicpo_wbc.sim.symbolic",
    "WorldState": "bicpo_wbc.sim.symbolic",
    "world_state": "bicpo_wbc.sim.symbolic",
    "TASK_TYPES": "bicpo_wbc.sim.tasks",
    "Handover": "bicpo_wbc.sim.tasks",
    "Insert": "bicpo_wbc.sim.tasks",
    "NextTo": "bicpo_wbc.sim.tasks",
    "PickUp": "bicpo_wbc.sim.tasks",
    "PlaceOnPad": "bicpo_wbc.sim.tasks",
    "Push": "bicpo_wbc.sim.tasks",
    "Slide": "bicpo_wbc.sim.tasks",
    "Stack": "bicpo_wbc.sim.tasks",
    "StackCubes": "bicpo_wbc.sim.tasks",
    "Task": "bicpo_wbc.sim.tasks",
    "all_tasks": "bicpo_wbc.sim.tasks",
    "feasible_tasks": "bicpo_wbc.sim.tasks",
    "sample_chain": "bicpo_wbc.sim.tasks",
    "sample_task": "bicpo_wbc.sim.tasks",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'bicpo_wbc.sim' has no attribute {name!r}")
    value = getattr(import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value
