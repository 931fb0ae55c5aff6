"""Simulation speed with the scripted experts: simulated seconds per wall second, and where the time goes.

    python benchmarks/sim.py [--episodes 12] [--delay 4] [--horizon 8]

Runs expert episodes (seeds 0, 1, ..., instruction types drawn as `sample_task` does) one after
the other in this process, on one core, and reports per suite the simulated time over the wall
time, and the share of the wall time spent in
    physics   MujocoServo._tick: one MuJoCo step with the servo's inverse-dynamics feedforward
    timing    JointTiming.plan and .setpoints: the servo's Ruckig trajectory per control cycle
    rollout   HandoffRollout.roll: the executor's handoff prediction per request
    IK        ChunkIK._map: mapping each task-space chunk to joint targets (the QP iterations and
              collision checks; the input checks around it land in "rest")
    expert    Expert.__call__: the plan and its chunk
    rest      everything else (executor bookkeeping, success predicates, episode bookkeeping)
The calls are timed by wrapping those methods (the wrappers' own cost lands in their share).
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections import defaultdict
from contextlib import contextmanager

from bicpo_wbc.episodes import expert_episode
from bicpo_wbc.runtime.rollout import HandoffRollout
from bicpo_wbc.sim.experts import Expert
from controllers.ik import ChunkIK
from controllers.servo import MujocoServo
from controllers.timing import JointTiming

#: (class, method, share) of the timed calls; none of them calls another.
_TIMED = (
    (MujocoServo, "_tick", "physics"),
    (JointTiming, "plan", "timing"),
    (JointTiming, "setpoints", "timing"),
    (HandoffRollout, "roll", "rollout"),
    (ChunkIK, "_map", "IK"),
)


@contextmanager
def _timed(totals: dict[str, float]):
    """Wrap the timed methods and Expert.__call__ for the block, adding their wall time to `totals`."""
    originals = [(cls, name, getattr(cls, name)) for cls, name, _ in _TIMED] + [(Expert, "__call__", Expert.__call__)]

    def wrap(method, share):
        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return method(*args, **kwargs)
            finally:
                totals[share] += time.perf_counter() - start

        return timed

    for cls, name, share in _TIMED:
        setattr(cls, name, wrap(getattr(cls, name), share))
    Expert.__call__ = wrap(Expert.__call__, "expert")
    try:
        yield
    finally:
        for cls, name, method in originals:
            setattr(cls, name, method)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=12)
    parser.add_argument("--delay", type=int, default=4)
    parser.add_argument("--horizon", type=int, default=8)
    args = parser.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores (runs on one), python {platform.python_version()}")
    shares = ("physics", "timing", "rollout", "IK", "expert", "rest")
    print("| suite | episodes | sim s | wall s | sim/wall | " + " | ".join(shares) + " |")
    print("|" + "---|" * (5 + len(shares)))
    for suite in ("panda", "aloha"):
        expert_episode(0, suite, None, args.delay, args.horizon)  # build the scene and IK outside the timing
        totals: dict[str, float] = defaultdict(float)
        simulated = 0.0
        start = time.perf_counter()
        with _timed(totals):
            for seed in range(args.episodes):
                result = expert_episode(seed, suite, None, args.delay, args.horizon)
                simulated += sum(result.seconds)
        wall = time.perf_counter() - start
        totals["rest"] = wall - sum(totals.values())
        cells = " | ".join(f"{totals[s] / wall:.0%}" for s in shares)
        speed = simulated / wall
        print(f"| {suite} | {args.episodes} | {simulated:.1f} | {wall:.1f} | {speed:.1f}x | {cells} |", flush=True)


if __name__ == "__main__":
    main()
