"""How joint or task-space targets become safe motion: the IK/QP safety layer (`ik`, `safety`),
Ruckig timing (`timing`) and the MuJoCo servo (`servo`).

The IK layer's public names are re-exported here, imported on first use (mink, qpsolvers and
scipy take about half a second to import; `controllers.timing` alone does not need them):

    >>> from controllers import ChunkIK, IKConfig
"""

from importlib import import_module

_EXPORTS = {
    "ArmLayout": "controllers.ik",
    "ChunkIK": "controllers.ik",
    "ChunkResult": "controllers.ik",
    "IKConfig": "controllers.ik",
    "TaskSpaceLayout": "controllers.ik",
    "rotation_from_6d": "controllers.ik",
    "rotation_to_6d": "controllers.ik",
    "task_space_chunk": "controllers.ik",
    "task_space_layout": "controllers.ik",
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
    "trajectory_position_range": "controllers.extrema",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'controllers' has no attribute {name!r}")
    value = getattr(import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value
