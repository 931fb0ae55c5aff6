"""How joint or task-space targets become safe motion: the task-space action representation
(`task_space`), the IK/QP safety layer (`ik`, its collision limit `collision_limit`, `safety`),
Ruckig timing (`timing`) and the MuJoCo servo (`servo`).

The public names are re-exported here, imported on first use (the IK brings in mink, qpsolvers
and scipy; `controllers.timing` and `controllers.task_space` do not need them):

    >>> from controllers import ChunkIK, IKConfig
"""

from importlib import import_module

_EXPORTS = {
    "ChunkIK": "controllers.ik",
    "ChunkResult": "controllers.ik",
    "IKConfig": "controllers.ik",
    "Clamp": "controllers.safety",
    "CollisionChecker": "controllers.safety",
    "IKConfigError": "controllers.safety",
    "InvalidChunkError": "controllers.safety",
    "InvalidSeedError": "controllers.safety",
    "NonFiniteInputError": "controllers.safety",
    "SafetyReport": "controllers.safety",
    "check_plan_within_limits": "controllers.safety",
    "collision_model": "controllers.safety",
    "resolve_groups": "controllers.safety",
    "ArmLayout": "controllers.task_space",
    "TaskSpaceLayout": "controllers.task_space",
    "rotation_from_6d": "controllers.task_space",
    "rotation_to_6d": "controllers.task_space",
    "task_space_chunk": "controllers.task_space",
    "task_space_layout": "controllers.task_space",
    "trajectory_position_range": "controllers.extrema",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'controllers' has no attribute {name!r}")
    value = getattr(import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value
