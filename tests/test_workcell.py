"""The IK checks the work cell the scene simulates, and its targets are safe in the scene itself.

Three properties: the IK's collision model is the scene's geometry (one description, the robot's
spec; a scene with another table hands that table to its IK); the IK checks every geom pair that
the scene's physics would collide between the robot and itself or the table, except the ones its
robot.toml waives by name; and no target the IK returns from a collision-free seed, for random
reachable chunks, penetrates the table or the robot's body in the scene by MuJoCo's own contacts.
"""

import dataclasses

import mujoco
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bicpo_wbc.sim.ik_audit import (
    CHUNK_KINDS,
    PENETRATION_TOLERANCE,
    AuditCounts,
    audit_chunk,
    collision_free_seed,
    random_chunk,
    scene_penetration,
)
from bicpo_wbc.sim.scenes import AlohaTabletopConfig, PandaTabletopConfig, aloha_tabletop, make_scene, panda_tabletop
from controllers.ik import ChunkIK, IKConfig
from robots.model import Robot
from robots.spec import TABLE_GEOM, TableSpec

#: Pairs the scene's physics collides that the IK does not check, and why (robot.toml says so).
#: Panda: the two fingers, whose gap the gripper command sets. ALOHA: the finger-tip spheres,
#: within 0.8 mm of the finger capsules that are checked.
WAIVED = {
    "panda": lambda a, b: {a, b} == {"panda_leftfinger", "panda_rightfinger"},
    "aloha": lambda a, b: any(name.split("/")[-1][:-1] in ("left_g", "right_g") for name in (a, b)),
}


@pytest.fixture(scope="module")
def cells():
    """Per robot: its default scene and an IK on the scene's table with the experts' config."""
    out = {}
    for name in ("panda", "aloha"):
        scene = make_scene(name)
        out[name] = (scene, ChunkIK(scene.robot, IKConfig.for_robot(scene.robot.spec), table=scene.table))
    return out


def _geom_key(model: mujoco.MjModel, g: int) -> tuple:
    """A geom's identity across models: its name, or its body's name and rank within the body."""
    name = model.geom(g).name
    if name:
        return (name,)
    body = model.geom_bodyid[g]
    rank = int(np.sum(model.geom_bodyid[:g] == body))
    return (model.body(body).name, rank)


def _geometry(model: mujoco.MjModel, g: int) -> tuple:
    return (
        int(model.geom_type[g]),
        model.body(model.geom_bodyid[g]).name,
        tuple(np.round(model.geom_size[g], 12)),
        tuple(np.round(model.geom_pos[g], 12)),
        tuple(np.round(model.geom_quat[g], 12)),
        int(model.geom_contype[g]),
        int(model.geom_conaffinity[g]),
        int(model.geom_dataid[g] >= 0),
    )


@pytest.mark.parametrize("name", ["panda", "aloha"])
def test_the_ik_collision_model_is_the_scene_geometry(cells, name):
    """Every geom of the IK's model is in the scene with the same shape, pose, body and contact
    filter; the table is the scene's table."""
    scene, ik = cells[name]
    scene_geoms = {_geom_key(scene.model, g): g for g in range(scene.model.ngeom)}
    for g in range(ik.model.ngeom):
        key = _geom_key(ik.model, g)
        assert key in scene_geoms, f"IK geom {key} is not in the scene"
        assert _geometry(ik.model, g) == _geometry(scene.model, scene_geoms[key]), key
    table = ik.model.geom(TABLE_GEOM)
    np.testing.assert_array_equal(table.size, scene.model.geom(TABLE_GEOM).size)
    np.testing.assert_array_equal(ik.model.geom_pos[table.id], scene.model.geom_pos[scene.model.geom(TABLE_GEOM).id])
    assert scene.table == scene.robot.spec.table and ik.table == scene.table


@pytest.mark.parametrize("name", ["panda", "aloha"])
def test_a_scene_that_moves_its_table_moves_the_iks(name):
    """A scene built on another table hands it to its IK: a configuration clear of the default
    table but inside the moved one is seen by the IK on the moved table only."""
    default = make_scene(name).table
    lift = {"panda": 0.45, "aloha": 0.25}[name]  # the top then cuts through the arm at home
    x, y, z = default.center
    moved = TableSpec(center=(x, y, z + lift), half_sizes=default.half_sizes)
    if name == "panda":
        scene = panda_tabletop(PandaTabletopConfig(table=moved))
    else:
        scene = aloha_tabletop(AlohaTabletopConfig(table=moved))
    assert scene.table == moved and scene.table_height == pytest.approx(default.top + lift)
    np.testing.assert_allclose(scene.model.geom_pos[scene.model.geom(TABLE_GEOM).id], moved.center)
    ik = ChunkIK(scene.robot, IKConfig.for_robot(scene.robot.spec), table=scene.table)
    home = scene.robot.spec.home
    assert ik.collision_distance(home) < 0
    assert ChunkIK(scene.robot, IKConfig.for_robot(scene.robot.spec)).collision_distance(home) > 0.01
    assert scene_penetration(scene, home)[0] > 0


def _scene_collided_pairs(scene) -> set[tuple[tuple, tuple]]:
    """Geom pairs, between the robot and itself or the table, that MuJoCo's collision filter in
    the scene admits: compatible contype/conaffinity, different welds, not the weld of a parent
    and its child, not both static, no <exclude> between their bodies."""
    model = scene.model
    robot_bodies = set(scene._robot_bodies.tolist())
    table = model.geom(TABLE_GEOM).id
    geoms = [
        g for g in range(model.ngeom) if (g == table or model.geom_bodyid[g] in robot_bodies)
        and (model.geom_contype[g] or model.geom_conaffinity[g])
    ]  # fmt: skip
    weld = model.body_weldid
    excluded = {(int(s >> 16), int(s & 0xFFFF)) for s in model.exclude_signature}
    pairs = set()
    for i, g1 in enumerate(geoms):
        for g2 in geoms[i + 1 :]:
            b1, b2 = model.geom_bodyid[g1], model.geom_bodyid[g2]
            w1, w2 = weld[b1], weld[b2]
            contype, conaffinity = model.geom_contype, model.geom_conaffinity
            if not (contype[g1] & conaffinity[g2] or contype[g2] & conaffinity[g1]):
                continue
            if w1 == w2 or w1 == weld[model.body_parentid[w2]] or w2 == weld[model.body_parentid[w1]]:
                continue
            if (min(b1, b2), max(b1, b2)) in excluded:
                continue
            pairs.add(tuple(sorted((_geom_key(model, g1), _geom_key(model, g2)))))
    return pairs


@pytest.mark.parametrize("name", ["panda", "aloha"])
def test_the_ik_checks_every_pair_the_scene_collides(cells, name):
    scene, ik = cells[name]
    checked = {tuple(sorted((_geom_key(ik.model, a), _geom_key(ik.model, b)))) for a, b in ik.checker.pairs}
    collided = _scene_collided_pairs(scene)
    assert checked <= collided  # nothing checked that the physics could not collide
    missing = {pair for pair in collided - checked if not WAIVED[name](pair[0][0], pair[1][0])}
    assert not missing, sorted(missing)[:10]
    assert len(checked) == {"panda": 98, "aloha": 210}[name]


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), kind=st.sampled_from(CHUNK_KINDS))
@pytest.mark.parametrize("name", ["panda", "aloha"])
def test_no_target_penetrates_the_scene(cells, name, seed, kind):
    """From a collision-free seed, every target of a random reachable chunk (walk, reach, into the
    table, folded onto itself) is clear in the scene by MuJoCo's own contacts."""
    scene, ik = cells[name]
    rng = np.random.default_rng(seed)
    start = collision_free_seed(scene, ik, rng)
    counts = AuditCounts()
    depths = audit_chunk(scene, ik, random_chunk(ik, start, kind, 8, rng), start, counts)
    assert counts.waypoints == 8 and max(depths) <= PENETRATION_TOLERANCE, counts.deepest


def test_the_audit_sees_penetration_without_self_collision_pairs(cells):
    """The scene check can fail: an IK without the self-collision groups lets a folded arm into
    itself, which the scene's contacts report."""
    scene, _ = cells["panda"]
    spec = scene.robot.spec
    groups = tuple(g for g in spec.collision_groups if "self" not in g.name)
    table_only = dataclasses.replace(spec, collision_groups=groups)

    ik = ChunkIK(Robot(table_only), IKConfig.for_robot(table_only), table=scene.table)
    rng = np.random.default_rng(0)
    counts = AuditCounts()
    for _ in range(40):
        start = collision_free_seed(scene, ik, rng)
        audit_chunk(scene, ik, random_chunk(ik, start, "self", 8, rng), start, counts)
    assert counts.penetrating > 0
    assert counts.deepest[1] is not None and TABLE_GEOM not in counts.deepest[1]
