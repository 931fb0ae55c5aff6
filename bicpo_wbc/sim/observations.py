"""Observations of a scene: the robot's proprioception and object-centric tokens, optionally RGB
frames, as the runtime's `Observation`; `scene_observer` is a policy source's observation function.

Object token layout (float64, TOKEN_DIM = 24 entries per object, world frame):

    [0:3]    position of the object's origin (its bounding-box center), m
    [3:9]    orientation, 6D: the first two columns of its rotation matrix, R[:, 0] then R[:, 1]
    [9:12]   size: full extents of its bounding box in its own frame, m
    [12:19]  color, one-hot over COLORS (red, green, blue, yellow, orange, purple, gray)
    [19:24]  category, one-hot over CATEGORIES (block, pad, peg, socket, cylinder)

Tokens are in the scene's object order (`scene.object_names`) and padded with zero rows to
`max_objects`; `object_mask` is True on the rows that hold an object.
"""

from __future__ import annotations

import functools

import mujoco
import numpy as np

from bicpo_wbc.runtime.observation import Observation, Observer
from bicpo_wbc.sim.errors import SceneError
from bicpo_wbc.sim.objects import CATEGORIES, COLORS
from bicpo_wbc.sim.render import SceneRenderer
from bicpo_wbc.sim.scenes import Scene
from robots.model import mujoco_frame_pose

#: Slices of the object token (see the module docstring).
TOKEN_LAYOUT: dict[str, slice] = {
    "position": slice(0, 3),
    "rotation_6d": slice(3, 9),
    "size": slice(9, 12),
    "color": slice(12, 12 + len(COLORS)),
    "category": slice(12 + len(COLORS), 12 + len(COLORS) + len(CATEGORIES)),
}
#: Entries per object token.
TOKEN_DIM = 12 + len(COLORS) + len(CATEGORIES)
#: Default number of token rows: enough for both suites (6 Panda, 7 ALOHA objects).
MAX_OBJECTS = 8

_COLOR_INDEX = {c: i for i, c in enumerate(COLORS)}
_CATEGORY_INDEX = {c: i for i, c in enumerate(CATEGORIES)}


def object_tokens(scene: Scene, max_objects: int = MAX_OBJECTS) -> tuple[np.ndarray, np.ndarray]:
    """Tokens (max_objects, TOKEN_DIM) and mask (max_objects,) of the scene's objects.

    Raises:
        SceneError: the scene has more objects than max_objects.
    """
    if len(scene.objects) > max_objects:
        raise SceneError(
            f"the {scene.suite} scene has {len(scene.objects)} objects, more than max_objects={max_objects}"
        )
    tokens = np.zeros((max_objects, TOKEN_DIM))
    for row, obj in zip(tokens, scene.objects):
        rotation = scene.data.xmat[obj.body].reshape(3, 3)
        row[TOKEN_LAYOUT["position"]] = scene.data.xpos[obj.body]
        row[TOKEN_LAYOUT["rotation_6d"]] = np.concatenate([rotation[:, 0], rotation[:, 1]])
        row[TOKEN_LAYOUT["size"]] = obj.spec.size
        row[TOKEN_LAYOUT["color"].start + _COLOR_INDEX[obj.spec.color]] = 1.0
        row[TOKEN_LAYOUT["category"].start + _CATEGORY_INDEX[obj.spec.category]] = 1.0
    mask = np.arange(max_objects) < len(scene.objects)
    return tokens, mask


def observe(scene: Scene, renderer: SceneRenderer | None = None, max_objects: int = MAX_OBJECTS) -> Observation:
    """The scene's observation now (as of the last forward or step).

    Args:
        scene: the scene.
        renderer: renders `images` from its cameras when given.
        max_objects: token rows (objects plus padding).
    """
    q, v = scene.servo.measured_q(), scene.servo.measured_v()
    poses = [mujoco_frame_pose(scene.model, scene.data, ee.frame) for ee in scene.robot.spec.end_effectors]
    ee_pose = np.zeros((len(poses), 7))
    for row, pose in zip(ee_pose, poses):
        row[:3] = pose[:3, 3]
        mujoco.mju_mat2Quat(row[3:], pose[:3, :3].ravel())
    tokens, mask = object_tokens(scene, max_objects)
    return Observation(
        q=q,
        v=v,
        objects=tokens,
        object_mask=mask,
        time=float(scene.data.time),
        gripper=q[[g.channel for g in scene.grippers]],
        ee_pose=ee_pose,
        images=None if renderer is None else renderer.render_all(),
    )


def scene_observer(scene: Scene, renderer: SceneRenderer | None = None, max_objects: int = MAX_OBJECTS) -> Observer:
    """The observation function `() -> Observation` of a scene (`observe` with these arguments),
    what `bicpo_wbc.runtime.source.PolicySource` calls at every request."""
    return functools.partial(observe, scene, renderer, max_objects)

