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
        pairs = np.asarray(self.checker.pairs, dtype=int).reshape(-1, 2)
        self._pair_list = [(int(g1), int(g2)) for g1, g2 in pairs]
        self._body_list = [(int(b1), int(b2)) for b1, b2 in model.geom_bodyid[pairs]]
        self._from, self._to = self._fromto[:3], self._fromto[3:]

    def compute_qp_inequalities(self, configuration: mink.Configuration, dt: float) -> mink.Constraint:
        """mink's rows for the pairs within the detection distance: per pair, the contact normal
        n (from the first geom's nearest point to the second's, normalized) times the difference
        of the two points' translational Jacobians, as `compute_contact_normal_jacobian` computes
        it (the same operations, without its per-call overhead), its sign turned for pairs apart."""
        model, data = self.model, configuration.data
        distmax, d_min, gain = self.collision_detection_distance, self.minimum_distance_from_collisions, self.gain
        near = self.checker.near(data, distmax).tolist()
        G, h = np.empty((len(near), model.nv)), np.empty(len(near))
        fromto, start, end, normal, jac1, jac2 = self._fromto, self._from, self._to, self._normal, self._jac1, self._jac2
        rows = 0
        for p in near:
            g1, g2 = self._pair_list[p]
            dist = mujoco.mj_geomDistance(model, data, g1, g2, distmax, fromto)
            if dist >= distmax - 1e-12:
                continue
            b1, b2 = self._body_list[p]
            np.subtract(end, start, out=normal)
            mujoco.mju_normalize3(normal)
            mujoco.mj_jac(model, data, jac2, None, end, b2)
            mujoco.mj_jac(model, data, jac1, None, start, b1)
            jac2 -= jac1
            row = normal @ jac2
            G[rows] = -row if dist >= 0 else row
            slack = gain * (dist - d_min) / dt if dist > d_min else 0.0
            h[rows] = slack + self.bound_relaxation
            rows += 1
        if not rows:
            return mink.Constraint()
        return mink.Constraint(G=G[:rows], h=h[:rows])
