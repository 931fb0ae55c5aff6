"""Exceptions raised by the simulation package."""

from bicpo_wbc.errors import BicpoError


class SimError(BicpoError):
    """Base class of the simulation package's errors."""


class SceneError(SimError, ValueError):
    """A scene that cannot be built or laid out, or a name the scene does not contain."""


class TaskError(SimError, ValueError):
    """A task that does not fit its scene, or a chain with no feasible next instruction."""


class RenderError(SimError, RuntimeError):
    """No OpenGL context for offscreen rendering (set MUJOCO_GL=egl), or an unknown camera."""
