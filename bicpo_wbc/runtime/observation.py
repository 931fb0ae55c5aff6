"""What a policy source observes at each request, from a simulated scene or a real arm.

A policy source calls an observation function, `() -> Observation`, once per request. In the lab
`bicpo_wbc.sim.observations.scene_observer(scene)` returns one; on a robot it reads the arm's
joint state and the perception's object tokens. The source reads `q`, `v`, `objects` and
`object_mask`; the other fields are there for whoever records or shows the observation.

Shapes: n command channels, N token rows, d_v entries per object token (the layout the policy
was trained with: the lab's is `bicpo_wbc.sim.observations.TOKEN_LAYOUT`, d_v = 24, N = 8).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from bicpo_wbc.errors import BicpoError


class ObservationError(BicpoError, ValueError):
    """An observation whose arrays do not have the shapes the robot and the policy expect."""


@dataclass(frozen=True)
class Observation:
    """What a policy sees at one instant (n channels, e end effectors, g grippers, N token rows).

    Attributes:
        q: (n,) measured channel positions (rad; grippers m per finger).
        v: (n,) measured channel velocities (rad/s; m/s).
        objects: (N, d_v) object tokens; rows where object_mask is False are zero.
        object_mask: (N,) bool, True where a row holds an object.
        time: the time of the measurement, s.
        gripper: (g,) measured opening of each gripper, m per finger (its channel of q), or None.
        ee_pose: (e, 7) end-effector poses: position (m), then quaternion (w, x, y, z), or None.
        images: (c, H, W, 3) uint8 RGB frames of the cameras, or None.
    """

    q: np.ndarray
    v: np.ndarray
    objects: np.ndarray
    object_mask: np.ndarray
    time: float = 0.0
    gripper: np.ndarray | None = None
    ee_pose: np.ndarray | None = None
    images: np.ndarray | None = None


#: An observation function: called once per request, returns the observation now.
Observer = Callable[[], Observation]
