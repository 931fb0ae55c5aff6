"""The collision limit of the IK's QP: mink's collision avoidance on the checked geom pairs.

The pairs are the robot spec's `[[collision]]` groups resolved on the IK's model (Panda: links,
hand and fingers against the table and against each other; ALOHA: arm against arm, each against
the table and against itself). Each pair within the detection distance d_max contributes one row
of G dq <= h (G: (rows, nv), h: (rows,)) in the displacement dq of the model's dofs: the contact
normal's Jacobian, bounded by the gain times the gap to the minimum distance d_min (m) over dt
(the IK passes dt = 1 s, its variable being the displacement, and keeps the arm dofs' columns).
The verified distance check that every returned target passes is the limit's `checker`
(`controllers.safety.CollisionChecker`, on the same pairs).
"""

from __future__ import annotations

import mink
import mujoco
import numpy as np
from mink.limits.collision_avoidance_limit import compute_contact_normal_jacobian

from controllers.safety import CollisionChecker


class ActiveCollisionLimit(mink.CollisionAvoidanceLimit):
    """mink's collision avoidance limit, evaluated on the pairs that can be inside the detection
    distance only, and returning only their rows.

    The pairs and their filtering (welded bodies, parent and child, contype/conaffinity) are
    mink's; the rows are mink's too (`compute_contact_normal_jacobian`, bound
    gain (d - d_min) / dt, or the relaxation once d <= d_min). The pairs that cannot be near are
    skipped by `CollisionChecker`'s lower bounds, which are tighter than mink's bounding spheres
    for a box as large as a table; mink's other pairs would be rows of zeros with an infinite
    bound, dropped to keep the QP small.
    """

    def __init__(
        self, model: mujoco.MjModel, geom_pairs, gain: float, minimum_distance: float, detection_distance: float
    ):
        super().__init__(
            model,
            geom_pairs,
            gain=gain,
            minimum_distance_from_collisions=minimum_distance,
            collision_detection_distance=detection_distance,
            broadphase=False,
        )
        self.checker = CollisionChecker(model, self.geom_id_pairs, cap=detection_distance)

    def compute_qp_inequalities(self, configuration: mink.Configuration, dt: float) -> mink.Constraint:
        model, data = self.model, configuration.data
        distmax, d_min = self.collision_detection_distance, self.minimum_distance_from_collisions
        rows, bounds = [], []
        for p in self.checker.near(data, distmax).tolist():
            g1, g2 = self.checker.pairs[p]
            dist = mujoco.mj_geomDistance(model, data, g1, g2, distmax, self._fromto)
            if dist >= distmax - 1e-12:
                continue
            row = compute_contact_normal_jacobian(
                model, data, g1, g2, self._fromto, self._normal, self._jac1, self._jac2
            )
            rows.append(-row if dist >= 0 else row)
            slack = self.gain * (dist - d_min) / dt if dist > d_min else 0.0
            bounds.append(slack + self.bound_relaxation)
        if not rows:
            return mink.Constraint()
        return mink.Constraint(G=np.array(rows), h=np.array(bounds))
