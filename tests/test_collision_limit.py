"""The IK's collision rows: mink's own, on the pairs that can be within the detection distance."""

import mink
import numpy as np
import pytest

from controllers.collision_limit import ActiveCollisionLimit
from controllers.ik import ChunkIK, IKConfig


@pytest.mark.parametrize("robot_name", ["panda", "aloha"])
def test_the_rows_are_minks_rows_of_the_pairs_within_the_detection_distance(robot_name, request):
    robot = request.getfixturevalue(robot_name)
    ik = ChunkIK(robot, IKConfig())
    limit = ik._collision
    assert isinstance(limit, ActiveCollisionLimit)
    reference = mink.CollisionAvoidanceLimit(
        limit.model, [([g1], [g2]) for g1, g2 in limit.geom_id_pairs], gain=limit.gain,
        minimum_distance_from_collisions=limit.minimum_distance_from_collisions,
        collision_detection_distance=limit.collision_detection_distance, broadphase=False,
    )  # fmt: skip
    rng = np.random.default_rng(3)
    configuration = ik.configuration
    compared = 0
    for _ in range(40):
        q = robot.random_configuration(rng, margin=0.0)
        configuration.update(ik._qpos(q))
        ours, theirs = limit.compute_qp_inequalities(configuration, 1.0), reference.compute_qp_inequalities(configuration, 1.0)
        kept = np.isfinite(theirs.h)
        if ours.inactive:
            assert not kept.any()
            continue
        np.testing.assert_array_equal(ours.G, theirs.G[kept])  # bit for bit, in the pairs' order
        np.testing.assert_array_equal(ours.h, theirs.h[kept])
        compared += len(ours.h)
    assert compared > 100
