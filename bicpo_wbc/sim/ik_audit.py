"""Audit the IK's outputs in the task scene itself: does any joint target it returns touch the
table or the robot's own body, by MuJoCo's collision detection?

The IK (`controllers.ik.ChunkIK`) keeps a minimum distance on the geom pairs that the robot's spec
declares, on its own collision model. This audit checks its targets against the ground truth
instead: the simulated scene (`make_scene`), with MuJoCo's own contact detection over every pair
the scene's physics checks between the robot and itself or the table (`Scene.robot_penetration`).
A waypoint penetrates when a contact is deeper than `PENETRATION_TOLERANCE`.

Seeds are collision-free configurations drawn uniformly within the position limits (no contact
in the scene, the IK's checked distance at least its minimum). Chunks (H waypoints each, task
space, from Pinocchio FK of joint configurations, so every chunk is reachable in pose):

    walk    a random walk from the seed, each joint by up to v_max T per waypoint;
    reach   the straight joint-space line from the seed to a random configuration (steps larger
            than v_max T: the IK lags behind and must stay safe meanwhile);
    table   a walk pushed 0.3 m down, into the table;
    self    every waypoint the pose of a random configuration that may fold the arm into itself.

    python -m bicpo_wbc.sim.ik_audit --robot panda --chunks 10000

prints, per kind, the chunks and waypoints mapped, the valid waypoints (of chunks the IK marks
valid), the penetrating ones among all and among valid, and the deepest penetration with its pair.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field

import mujoco
import numpy as np

import robots
from bicpo_wbc.cli import non_negative_int, positive_int
from bicpo_wbc.errors import BicpoError
from bicpo_wbc.sim.scenes import Scene, make_scene
from controllers.ik import ChunkIK, IKConfig
from controllers.task_space import task_space_chunk

#: A contact deeper than this counts as penetrating, m.
PENETRATION_TOLERANCE = 1e-3
#: The chunk kinds of the module docstring.
CHUNK_KINDS = ("walk", "reach", "table", "self")


class AuditError(BicpoError, ValueError):
    """A bad audit argument: an unknown chunk kind, a horizon or a count below 1."""


def scene_penetration(scene: Scene, q: np.ndarray) -> tuple[float, tuple[str, str] | None]:
    """Deepest robot-robot or robot-table penetration, m, with the robot at channel configuration
    q (n,) in `scene` (objects where they are), by `mj_kinematics` and `mj_collision`."""
    indices = scene.servo.indices
    scene.data.qpos[indices.qpos] = q[indices.channel]
    mujoco.mj_kinematics(scene.model, scene.data)
    mujoco.mj_collision(scene.model, scene.data)
    return scene.robot_penetration()


def collision_free_seed(scene: Scene, ik: ChunkIK, rng: np.random.Generator, tries: int = 10_000) -> np.ndarray:
    """A configuration (n,) drawn uniformly within the limits with no robot contact in the scene
    and every pair the IK checks at least its minimum distance apart.

    Raises:
        AuditError: none found in `tries` draws.
    """
    spec = scene.robot.spec
    for _ in range(tries):
        q = rng.uniform(spec.position_min, spec.position_max)
        if scene_penetration(scene, q)[0] == 0.0 and ik.collision_distance(q) >= ik.config.min_distance:
            return q
    raise AuditError(f"no collision-free configuration of {spec.name} in {tries} draws")


def random_chunk(ik: ChunkIK, seed: np.ndarray, kind: str, horizon: int, rng: np.random.Generator) -> np.ndarray:
    """A task-space chunk (H, d_a) of the given kind (see the module docstring) from `seed` (n,)."""
    spec = ik.spec
    low, high = spec.position_min, spec.position_max
    step = spec.velocity_max * spec.control_period
    if kind in ("walk", "table"):
        joints = np.clip(seed + np.cumsum(rng.uniform(-1.0, 1.0, (horizon, spec.n)) * step, axis=0), low, high)
    elif kind == "reach":
        goal = rng.uniform(low, high)
        joints = seed + np.linspace(1.0 / horizon, 1.0, horizon)[:, None] * (goal - seed)
    elif kind == "self":
        joints = np.tile(rng.uniform(low, high), (horizon, 1))
    else:
        raise AuditError(f"unknown chunk kind {kind!r}; kinds: {', '.join(CHUNK_KINDS)}")
    chunk = task_space_chunk(ik.robot, joints)
    if kind == "table":
        for arm in ik.layout.arms:
            chunk[:, arm.position.start + 2] -= 0.3
    return chunk


@dataclass
class AuditCounts:
    """What one chunk kind's audit found.

    Attributes:
        chunks, waypoints: mapped.
        valid_waypoints: waypoints of chunks the IK marked valid.
        penetrating: waypoints deeper than the tolerance, of all chunks.
        penetrating_valid: the same among valid chunks' waypoints.
        deepest: the deepest penetration seen, m, and its geom pair.
    """

    chunks: int = 0
    waypoints: int = 0
    valid_waypoints: int = 0
    penetrating: int = 0
    penetrating_valid: int = 0
    deepest: tuple[float, tuple[str, str] | None] = field(default=(0.0, None))


def audit_chunk(scene: Scene, ik: ChunkIK, chunk: np.ndarray, seed: np.ndarray, counts: AuditCounts) -> list[float]:
    """Map one chunk from `seed` and check every returned target in the scene; adds to `counts`.
    Returns the penetration depth of each waypoint, m."""
    result = ik.solve(chunk, seed)
    depths = []
    counts.chunks += 1
    for q in result.targets:
        depth, pair = scene_penetration(scene, q)
        depths.append(depth)
        counts.waypoints += 1
        counts.valid_waypoints += result.valid
        if depth > PENETRATION_TOLERANCE:
            counts.penetrating += 1
            counts.penetrating_valid += result.valid
        if depth > counts.deepest[0]:
            counts.deepest = (depth, pair)
    return depths


def audit(
    robot: str, chunks: int, *, horizon: int = 16, seed: int = 0, config: IKConfig | None = None
) -> dict[str, AuditCounts]:
    """Audit `chunks` chunks of every kind (new collision-free seed each) in `robot`'s default
    scene, with the IK of `config` (default: the robot's own, `IKConfig.for_robot`) on the
    scene's table."""
    if chunks < 1 or horizon < 1:
        raise AuditError(f"chunks {chunks} and horizon {horizon} must be >= 1")
    scene = make_scene(robot)
    ik = ChunkIK(scene.robot, IKConfig.for_robot(scene.robot.spec) if config is None else config, table=scene.table)
    rng = np.random.default_rng(seed)
    results = {}
    for kind in CHUNK_KINDS:
        counts = AuditCounts()
        for _ in range(chunks):
            start = collision_free_seed(scene, ik, rng)
            audit_chunk(scene, ik, random_chunk(ik, start, kind, horizon, rng), start, counts)
        results[kind] = counts
    return results


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", choices=robots.available_robots(), default="panda")
    parser.add_argument("--chunks", type=positive_int, default=1000, help="chunks per kind (default 1000)")
    parser.add_argument("--horizon", type=positive_int, default=16)
    parser.add_argument("--seed", type=non_negative_int, default=0)
    args = parser.parse_args(argv)
    print(f"{args.robot}: {args.chunks} chunks per kind of H = {args.horizon}, seed {args.seed}; "
          f"penetrating: deeper than {PENETRATION_TOLERANCE * 1e3:g} mm")  # fmt: skip
    print(f"{'kind':6s} {'chunks':>7s} {'waypoints':>10s} {'valid wp':>9s} {'pen.':>6s} {'pen. valid':>10s}  deepest")
    for kind, c in audit(args.robot, args.chunks, horizon=args.horizon, seed=args.seed).items():
        depth, pair = c.deepest
        where = f"{depth * 1e3:.2f} mm {pair}" if pair else "none"
        print(f"{kind:6s} {c.chunks:7d} {c.waypoints:10d} {c.valid_waypoints:9d} {c.penetrating:6d} "
              f"{c.penetrating_valid:10d}  {where}")  # fmt: skip


if __name__ == "__main__":
    main()
