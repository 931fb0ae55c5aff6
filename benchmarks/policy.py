"""CPU inference latency per chunk (batch 1) of every policy, side by side, and training speed.

    OMP_NUM_THREADS=1 python benchmarks/policy.py [--bundles DIR] [--repeats 30]

With --bundles (a folder of trained bundles, e.g. bicpo_wbc/checkpoints/panda) the shipped
networks are timed; without it, freshly initialized ones of the same sizes. Latency covers
`condition` and `sample` for one request: BICPO-VLA in its config's Euler steps (two expert
evaluations each; the row "bicpo, 1 step" is the paper's two evaluations), flow matching 10
Euler steps, RTC 10 steps each with a vector-Jacobian product through the network, Legato 10
steps. Ratios are to BICPO-VLA. Training: samples per second of one optimizer step, batch 64.

    OMP_NUM_THREADS=1 python benchmarks/policy.py --train-against REV [--train-data DIR] [--train-rounds 5]

adds BICPO-VLA's training throughput on demonstration pairs, this tree against the training code
of git revision REV, old and new alternating in fresh processes (`benchmarks/training.py
throughput`; without --train-data, 40 episodes are recorded into a temporary folder first).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import platform
import tempfile
from pathlib import Path

import torch

import robots
from bicpo_wbc.runtime.bundle import load_bundle
from bicpo_wbc.runtime.features import PairLayout
from bicpo_wbc.train.imitation import ModelSize, make_policy, suite_tokenizer
from policies.base import PolicyBatch
from policies.rtc import RTCConfig, RTCSampler
from timing import median_seconds


def _batch(robot, layout, tokenizer, batch_size: int, d_a: int, generator: torch.Generator) -> PolicyBatch:
    n, T, H = robot.spec.n, layout.history, layout.horizon
    ids, mask = tokenizer.encode(["pick up the red block"] * batch_size, length=layout.max_instruction)
    rand = lambda *shape: torch.randn(*shape, generator=generator)  # noqa: E731
    return PolicyBatch(
        instruction=ids,
        instruction_mask=mask,
        visual=rand(batch_size, T, 8, 24),
        visual_mask=torch.ones(batch_size, T, 8, dtype=torch.bool),
        proprio=rand(batch_size, T, layout.proprio_dim(robot.spec)),
        executed=rand(batch_size, T, n),
        history_mask=torch.ones(batch_size, T, dtype=torch.bool),
        handoff=rand(batch_size, 6 * n),
        prefix=rand(batch_size, H, d_a),
        delay=torch.full((batch_size,), 4),
        target=rand(batch_size, H, d_a),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="panda")
    parser.add_argument("--bundles", type=Path, default=None)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--train-against", metavar="REV", default=None)
    parser.add_argument("--train-data", type=Path, default=None)
    parser.add_argument("--train-steps", type=int, default=30)
    parser.add_argument("--train-rounds", type=int, default=5)
    args = parser.parse_args()
    robot = robots.load_robot(args.robot)
    tokenizer = suite_tokenizer(args.robot)
    generator = torch.Generator().manual_seed(0)
    policies, layouts = {}, {}
    for kind in ("bicpo", "flow-matching", "legato"):
        if args.bundles is not None:
            bundle = load_bundle(args.bundles / kind, robot=args.robot)
            policies[kind], layouts[kind] = bundle.policy, bundle.layout
        else:  # the pipeline's layout
            layouts[kind] = PairLayout(alignment="handoff" if kind == "bicpo" else "request", proprio="position")
            policies[kind] = make_policy(kind, robot, layouts[kind], tokenizer, ModelSize())
    policies["bicpo, 1 step"] = copy.deepcopy(policies["bicpo"])  # the paper's two expert evaluations
    policies["bicpo, 1 step"].config = dataclasses.replace(policies["bicpo"].config, sampling_steps=1)
    policies["rtc"] = RTCSampler(policies["flow-matching"], RTCConfig(execution_horizon=8))
    d_a = policies["bicpo"].config.action_dim
    layout = layouts["bicpo"]  # every policy reads the same inputs; only their alignment differs
    one = _batch(robot, layout, tokenizer, 1, d_a, generator)
    print(f"machine: {platform.machine()}, torch {torch.__version__}, threads {torch.get_num_threads()}")
    print(f"{'policy':14s} {'latency':>9s} {'vs BICPO':>9s} {'train samples/s':>16s}")
    base = None
    for kind in ("bicpo", "bicpo, 1 step", "flow-matching", "rtc", "legato"):
        policy = policies[kind].eval()

        def infer():
            with torch.no_grad():
                policy.sample(policy.condition(one), generator=generator)

        latency = median_seconds(infer, args.repeats)
        base = base or latency
        train_rate = "-"
        if kind not in ("rtc", "bicpo, 1 step"):
            trainee = policies[kind].train()
            optimizer = torch.optim.AdamW(trainee.parameters(), lr=1e-4)
            batch = _batch(robot, layout, tokenizer, 64, d_a, generator)

            def step():
                loss = trainee.loss(batch, generator=generator)
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()

            train_rate = f"{64 / median_seconds(step, max(3, args.repeats // 5)):.0f}"
        print(f"{kind:14s} {latency * 1e3:7.1f}ms {latency / base:8.2f}x {train_rate:>16s}")
    if args.train_against is not None:
        import training

        with tempfile.TemporaryDirectory() as scratch:
            data = args.train_data or training.record_dataset(Path(scratch) / "demos", 40, 1, 137)
            training.throughput(data, args.train_against, args.train_steps, args.train_rounds)


if __name__ == "__main__":
    main()
