"""Rollout cost beside simulating the same k control periods in MuJoCo, and Pinocchio FK time.

    python benchmarks/rollout.py [--repeats 200] [--k 5]

Prints, per robot and command stream, the median time of one rollout (k cycles of Ruckig + FK
at the handoff), of the MuJoCo servo executing the same k cycles, their ratio, and the median
time of one FK call. Streams: "smooth", commands moving at 30% of v_max in a fixed random
direction (what chunks look like); "random", a random walk that turns every cycle at up to 50%
of v_max (the worst case: long Ruckig trajectories that come near limits get their exact
position range checked).
"""

from __future__ import annotations

import argparse
import platform

import numpy as np

import robots
from bicpo_wbc.rollout import HandoffRollout
from controllers.servo import MujocoServo
from timing import median_seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--k", type=int, default=5)
    args = parser.parse_args()
    print(f"machine: {platform.machine()} {platform.processor() or ''}, python {platform.python_version()}")
    print(f"{'robot':6s} {'stream':7s} {'rollout':>10s} {'MuJoCo sim':>11s} {'sim/rollout':>12s} {'FK':>8s}")
    for name, stream in [(r, s) for r in robots.available_robots() for s in ("smooth", "random")]:
        robot = robots.load_robot(name)
        spec = robot.spec
        rollout, servo = HandoffRollout(robot), MujocoServo(robot)
        rng = np.random.default_rng(0)
        q0 = robot.random_configuration(rng, margin=0.2)
        period_step = spec.velocity_max * spec.control_period
        if stream == "smooth":
            steps = np.tile(rng.choice([-0.3, 0.3], spec.n) * period_step, (args.k, 1))
        else:
            steps = rng.uniform(-0.5, 0.5, (args.k, spec.n)) * period_step
        commands = np.clip(q0 + np.cumsum(steps, axis=0), spec.position_min, spec.position_max)
        start_state = servo.reset(q0)

        def simulate():
            servo.reset(q0)
            for command in commands:
                servo.execute(command)

        t_roll = median_seconds(lambda: rollout.roll(start_state, commands), args.repeats, warm_up=False)
        t_sim = median_seconds(simulate, max(args.repeats // 10, 5), warm_up=False)
        t_fk = median_seconds(lambda: robot.fk(q0), args.repeats * 5, warm_up=False)
        print(f"{name:6s} {stream:7s} {t_roll * 1e6:8.0f}us {t_sim * 1e3:9.2f}ms {t_sim / t_roll:11.1f}x {t_fk * 1e6:6.1f}us")


if __name__ == "__main__":
    main()
