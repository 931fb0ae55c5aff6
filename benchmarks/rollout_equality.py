"""The rollout and the servo's timing of this tree against those of a git revision, bit for bit.

    python benchmarks/rollout_equality.py --against REV [--streams 300] [--k 5]

Per robot, `--streams` requests of each stream of `benchmarks/rollout.py` (smooth, random, near)
and as many of a harder near-limit generator (any acceleration, targets pushed into the limits,
so that many are refused): `HandoffRollout.roll` of both trees must give the same handoff state
(q, v, a, command, FK poses and velocities) bit for bit or raise the same error with the same
text; `JointTiming.run_checked` of both, and the cycle-by-cycle `plan` and `setpoints` of both,
must give the same end states, setpoints and refusals. Prints the counts; exits 1 on the first
difference. A timing check, not a benchmark: it asserts equality, never speed.
"""

from __future__ import annotations

import argparse
import sys
from functools import partial
from pathlib import Path

import numpy as np
from rollout import STREAMS, baseline_rollout, request

import robots
from bicpo_wbc.runtime.rollout import HandoffRollout
from controllers.errors import TrajectoryError
from controllers.timing import JointTiming, ServoState

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_timing import near_limit_stream  # noqa: E402  the tests' near-limit generator, one definition


def _outcome(fn) -> tuple[str, bytes | str]:
    """("state", the bytes of what fn() returns) or ("refused", the error's type and text)."""
    try:
        return "state", _bytes(fn())
    except (TrajectoryError, ValueError) as error:
        return "refused", f"{type(error).__name__}: {error}"


def _bytes(result) -> bytes:
    """The bytes of a HandoffState, a ServoState (of either tree: duck-typed), an array or a
    tuple of them."""
    if hasattr(result, "handoff"):
        parts = (result.handoff, result.before_last, result.delta, result.ee_poses, result.ee_velocities)
        return b"".join(_bytes(x) for x in parts)
    if hasattr(result, "vector"):
        return np.concatenate([result.vector(), result.command]).tobytes()
    if isinstance(result, tuple):
        return b"".join(_bytes(x) for x in result)
    return np.asarray(result).tobytes()


def _cycles(timing, state: ServoState, targets: np.ndarray) -> tuple:
    """`plan` and `setpoints` cycle by cycle, as the servo runs them: each cycle's setpoints and
    the end state."""
    out = []
    for target in targets:
        plan = timing.plan(state, target)
        out.append(timing.setpoints(plan))
        state = plan.end_state()
    return (*out, state)


def compare(name: str, against: str, streams: int, k: int) -> dict[str, int]:
    """Counts of compared requests and refusals per kind; raises SystemExit on a difference."""
    robot = robots.load_robot(name)
    old_rollout, old_timing = baseline_rollout(against)
    rollouts = (HandoffRollout(robot), old_rollout(robot))
    timings = (JointTiming(robot.spec), old_timing(robot.spec))
    counts: dict[str, int] = {}
    for kind in (*STREAMS, "hard"):
        rng = np.random.default_rng([0, STREAMS.index(kind) if kind in STREAMS else len(STREAMS)])
        refused = 0
        for i in range(streams):
            if kind == "hard":
                state, commands = near_limit_stream(robot.spec, rng, k)
            else:
                state, commands = request(robot, kind, k, rng)
            checks = {
                "roll": [_outcome(partial(r.roll, state, commands)) for r in rollouts],
                "run_checked": [_outcome(partial(t.run_checked, state, commands)) for t in timings],
                "plan": [_outcome(partial(_cycles, t, state, commands)) for t in timings],
            }
            for check, (new, old) in checks.items():
                if new != old:
                    raise SystemExit(f"{name} {kind} request {i}: {check} differs:\n  new {new[0]} {new[1]!r:.300}"
                                     f"\n  old {old[0]} {old[1]!r:.300}")  # fmt: skip
            refused += checks["roll"][0][0] == "refused"
        counts[kind] = refused
        print(f"{name} {kind}: {streams} requests equal bit for bit ({refused} refused by both, same text)")
    return counts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--against", required=True, help="git revision to compare with")
    parser.add_argument("--streams", type=int, default=300)
    parser.add_argument("--k", type=int, default=5)
    args = parser.parse_args()
    for name in robots.available_robots():
        compare(name, args.against, args.streams, args.k)


if __name__ == "__main__":
    main()
