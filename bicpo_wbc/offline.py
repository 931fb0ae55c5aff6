"""An offline, request-level measure of a preference stage: did it move what it optimizes?

    python -m bicpo_wbc.offline --robot panda \\
        --reference bicpo_wbc/checkpoints/panda/bicpo-warmup --policy bicpo_wbc/checkpoints/panda/bicpo \\
        --requests runs/panda/held-out --record-episodes 40 [--pairs runs/panda/preference/bicpo-warmup]

Held-out requests: recorded by running the reference on the episode set "held-out"
(`bicpo_wbc.evaluate.SEED_SETS`), which no preference stage builds pairs from; `--requests` is
recorded once (`--record-episodes`) and read afterwards. On each request both policies draw M
chunks from the same M noises (common noise: the candidates' seeds, `noise_seed`), each chunk is
mapped by ChunkIK from the request's rolled handoff state as the executor maps it
(`map_candidate`: an invalid chunk is one the executor would drop; `--unbounded`: without the
IK's stream bound, as a stage ranked with `CandidateConfig.rank_unbounded` sees it), and its first joint target
a_0 is scored against the request's last two outgoing commands:

    J_jump, J_trend      eq:preference_cost, rad^2 with the robot's channel scales
    seam ratio           J_jump over the mean same-W step cost of the chunk's own targets
                         (1.0: the seam is as smooth as the chunk, `bicpo_wbc.runtime.costs.seam_ratios`)

A request's cost is the mean over its valid samples. The comparison keeps the requests where
both policies have a valid sample and reports the ratio of the tuned policy's mean cost over the
reference's with a paired cluster bootstrap interval over episodes (`bicpo_wbc.stats.paired_ratio`),
the share of samples above the catastrophic jump, and, given the preference pairs, the mean
energy of their preferred and rejected chunks under both policies at the flow times the
sampler visits (the support of what DPO prefers must not fall away).

Shapes: R requests, M samples per request, n command channels.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

import robots
from bicpo_wbc import stats
from bicpo_wbc.cli import positive_int
from bicpo_wbc.errors import BicpoError
from bicpo_wbc.evaluate import CATASTROPHIC_JUMP, POLICY_SECONDS, seed_set
from bicpo_wbc.runtime.bundle import load_bundle
from bicpo_wbc.runtime.costs import continuation_costs, step_costs
from bicpo_wbc.runtime.source import policy_ik_config
from bicpo_wbc.train.candidates import PreferencePairs, load_parts, map_candidate, noise_seed, seeded_noise
from bicpo_wbc.train.dpo import draw_energy_samples, mean_energy, pair_batch
from bicpo_wbc.train.requests import RequestBuffer, record_requests
from controllers.ik import ChunkIK
from controllers.safety import InvalidSeedError
from policies.base import ChunkPolicy


class OfflineError(BicpoError, ValueError):
    """Scores that cannot be compared (other requests, other sample counts) or no request where
    both policies produced a valid chunk."""


@dataclass(frozen=True)
class RequestScores:
    """One policy's M samples on R requests.

    Attributes:
        jump, trend: (R, M) J_jump and J_trend of each sample's a_0, rad^2 (nan where invalid).
        seam: (R, M) its seam ratio (nan where invalid; inf where the chunk does not move).
        valid: (R, M) bool, the sample mapped to safe joint targets.
    """

    jump: np.ndarray
    trend: np.ndarray
    seam: np.ndarray
    valid: np.ndarray


def seam_ratio(jump: float, targets: np.ndarray, scales: np.ndarray) -> float:
    """J_jump over the mean step cost ||a_{i+1} - a_i||_W^2 of a chunk's joint targets (H', n);
    where the chunk does not move, inf for a jump > 0 and 1.0 without one."""
    interior = step_costs(targets, scales)
    mean = float(interior.mean()) if interior.size else 0.0
    if mean > 0:
        return jump / mean
    return math.inf if jump > 0 else 1.0


@torch.no_grad()  # not inference_mode: RTC's guidance differentiates through the network
def score_requests(
    policy: ChunkPolicy, requests: RequestBuffer, ik: ChunkIK, normalizer, *, samples: int = 8, seed: int = 0,
    batch_size: int = 32, bounded: bool = True,
) -> RequestScores:  # fmt: skip
    """Draw `samples` chunks per request from `policy` (eval mode) with noises seeded
    noise_seed(seed, r, j), map them (map_candidate; `bounded` False: without the IK's stream
    bound, the continuation the policy proposes) and score them (see the module docstring);
    a request whose handoff state is not a safe IK seed has no valid sample."""
    if samples < 1:
        raise OfflineError(f"samples = {samples}, expected >= 1")
    policy.eval()
    R, M = len(requests), samples
    H, d_a = requests.prefix.shape[1:]
    scales = ik.spec.channel_scales
    jump, trend, seam = (np.full((R, M), np.nan) for _ in range(3))
    valid = np.zeros((R, M), dtype=bool)
    for start in range(0, R, batch_size):
        index = np.arange(start, min(start + batch_size, R))
        condition = policy.condition(requests.batch(np.repeat(index, M)))
        noise = torch.stack([seeded_noise(noise_seed(seed, r, j), H, d_a) for r in index for j in range(M)])
        chunks = policy.sample(condition, noise=noise).reshape(len(index), M, H, d_a).numpy()
        for row, r in enumerate(index):
            for j in range(M):
                try:
                    targets = map_candidate(ik, requests, int(r), chunks[row, j], normalizer, bounded=bounded)
                except InvalidSeedError:  # an unsafe handoff state: the IK maps no chunk from it
                    break
                if targets is None:
                    continue
                costs = continuation_costs(targets[0], requests.outgoing[r], scales)
                jump[r, j], trend[r, j] = float(costs.jump), float(costs.trend)
                seam[r, j] = seam_ratio(jump[r, j], targets, scales)
                valid[r, j] = True
    return RequestScores(jump, trend, seam, valid)


@dataclass(frozen=True)
class PolicySummary:
    """One policy's means over the compared requests: J_jump, J_trend (rad^2), the J_jump of the
    best of its M samples by J_cont (`best_of_jump`: what picking among the samples online would
    reach, the upper bound a preference stage distils), the median seam ratio over valid
    samples, the share of valid samples with J_jump > CATASTROPHIC_JUMP and the share of valid
    samples overall."""

    jump: float
    trend: float
    best_of_jump: float
    seam_median: float
    catastrophic: float
    valid: float


@dataclass(frozen=True)
class OfflineComparison:
    """The tuned policy against its reference on the same requests and noises.

    Attributes:
        requests, episodes: compared requests (both policies valid at least once) and their episodes.
        reference, policy: their PolicySummary.
        jump_ratio, trend_ratio: mean cost of the policy over the reference's with the paired
            cluster bootstrap interval over episodes; below 1 is an improvement.
        energies: mean energy of the pairs' preferred and rejected chunks under the reference and
            the policy ({"reference": [E+, E-], "policy": [E+, E-]}), or None without pairs.
    """

    requests: int
    episodes: int
    reference: PolicySummary
    policy: PolicySummary
    jump_ratio: stats.Interval
    trend_ratio: stats.Interval
    energies: dict | None = None


def _summary(scores: RequestScores, keep: np.ndarray) -> PolicySummary:
    valid = scores.valid[keep]
    jump = scores.jump[keep][valid]
    cont = np.where(valid, scores.jump[keep] + scores.trend[keep], np.inf)  # eq:preference_cost, lambdas 1
    best = scores.jump[keep][np.arange(cont.shape[0]), np.argmin(cont, axis=1)]
    return PolicySummary(
        jump=float(np.mean(_request_means(scores.jump, scores.valid)[keep])),
        trend=float(np.mean(_request_means(scores.trend, scores.valid)[keep])),
        best_of_jump=float(np.mean(best)),
        seam_median=float(np.median(scores.seam[keep][valid])),
        catastrophic=float(np.mean(jump > CATASTROPHIC_JUMP)),
        valid=float(np.mean(scores.valid)),
    )


def _request_means(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(R,) the mean over each request's valid samples (nan without one)."""
    counts = valid.sum(axis=1)
    sums = np.where(valid, values, 0.0).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)


def compare_offline(
    reference: RequestScores, policy: RequestScores, episode: np.ndarray, *, resamples: int = stats.DEFAULT_RESAMPLES,
    seed: int = 0,
) -> OfflineComparison:  # fmt: skip
    """Compare two policies' scores on the same requests (episode (R,): each request's episode id).

    Raises:
        OfflineError: differently shaped scores, or no request valid for both.
    """
    if reference.jump.shape != policy.jump.shape or episode.shape != reference.jump.shape[:1]:
        raise OfflineError(f"scores {reference.jump.shape} and {policy.jump.shape} with {episode.shape} episode ids: "
                           "expected the same (R, M) and (R,)")  # fmt: skip
    keep = reference.valid.any(axis=1) & policy.valid.any(axis=1)
    if not keep.any():
        raise OfflineError("no request where both policies produced a valid chunk")
    episodes, cluster = np.unique(episode[keep], return_inverse=True)

    def sums(scores: RequestScores, field: str) -> np.ndarray:
        means = _request_means(getattr(scores, field), scores.valid)[keep]
        return np.bincount(cluster, weights=means, minlength=episodes.size)

    counts = np.bincount(cluster, minlength=episodes.size).astype(np.float64)
    common = {"resamples": resamples, "seed": seed}
    ratio = {f: stats.paired_ratio(sums(reference, f), counts, sums(policy, f), counts, **common) for f in ("jump", "trend")}
    return OfflineComparison(int(keep.sum()), int(episodes.size), _summary(reference, keep), _summary(policy, keep),
                             ratio["jump"], ratio["trend"])  # fmt: skip


@torch.no_grad()
def pair_energies(
    policy: ChunkPolicy, pairs: PreferencePairs, requests: RequestBuffer, *, draws: int = 8, seed: int = 0,
    batch_size: int = 64,
) -> tuple[float, float]:  # fmt: skip
    """Mean energy (E(A+), E(A-)) of the pairs under `policy`, each the mean native energy over
    `draws` seeded draws at the policy's sampling_times(), on the handoff window the pairs'
    energies were scored on (their meta["energy_window"]; absent: the whole chunk), the energy a
    preference stage on them optimizes."""
    generator = torch.Generator().manual_seed(seed)
    window = pairs.meta.get("energy_window")
    plus, minus = [], []
    for start in range(0, len(pairs), batch_size):
        batch = pair_batch(pairs, requests, np.arange(start, min(start + batch_size, len(pairs))), window)
        shared = draw_energy_samples(draws, batch.preferred, generator, policy.sampling_times())
        condition = policy.condition(batch.requests)
        plus.append(mean_energy(policy, condition, batch.preferred, shared, batch.weights).double().numpy())
        minus.append(mean_energy(policy, condition, batch.rejected, shared, batch.weights).double().numpy())
    return float(np.concatenate(plus).mean()), float(np.concatenate(minus).mean())


def held_out_requests(reference_bundle, path: Path, episodes: int | None) -> RequestBuffer:
    """The held-out requests in `path`, recorded there first from `episodes` runs of the
    reference on the episode set "held-out" when `path` holds none.

    Raises:
        OfflineError: nothing in `path` and no episode count to record.
    """
    if (path / "meta.json").is_file():
        return RequestBuffer.load(path)
    if not episodes:
        raise OfflineError(f"{path}: no recorded requests; pass --record-episodes to record them")
    robot = reference_bundle.robot
    buffer = record_requests(reference_bundle, episodes=episodes, max_seconds=POLICY_SECONDS[robot],
                             seed=seed_set("held-out"))  # fmt: skip
    buffer.save(path)
    return buffer


def comparison_table(result: OfflineComparison, names: tuple[str, str]) -> str:
    """A markdown table of the comparison."""
    lines = [
        (f"{result.requests} held-out requests from {result.episodes} episodes, the same noises for both policies; "
         "ratios with 95% paired bootstrap intervals over episodes"),
        "",
        "| policy | J_jump | J_trend | J_jump, best of M by J_cont | seam ratio (median) | J_jump > 0.05 | valid samples |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, s in zip(names, (result.reference, result.policy)):
        lines.append(f"| {name} | {s.jump:.3e} | {s.trend:.3e} | {s.best_of_jump:.3e} | {s.seam_median:.2f} | "
                     f"{s.catastrophic:.2%} | "
                     f"{s.valid:.1%} |")  # fmt: skip
    j, t = result.jump_ratio, result.trend_ratio
    ratios = (f"{names[1]} / {names[0]}: J_jump x{j.estimate:.3f} [{j.low:.3f}, {j.high:.3f}], "
              f"J_trend x{t.estimate:.3f} [{t.low:.3f}, {t.high:.3f}]")  # fmt: skip
    lines += ["", ratios]
    if result.energies is not None:
        ref, pol = result.energies["reference"], result.energies["policy"]
        lines.append(f"preferred-chunk energy {ref[0]:.4g} -> {pol[0]:.4g}, rejected {ref[1]:.4g} -> {pol[1]:.4g}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Offline request-level measure of a preference stage.")
    parser.add_argument("--robot", required=True, choices=robots.available_robots())
    parser.add_argument("--reference", required=True, type=Path, help="the bundle before the preference stage")
    parser.add_argument("--policy", required=True, type=Path, help="the bundle after it")
    parser.add_argument("--requests", required=True, type=Path, help="held-out requests (recorded here if absent)")
    parser.add_argument("--record-episodes", type=positive_int, default=None,
                        help="episodes of the held-out set to record into --requests when it holds none")
    parser.add_argument("--pairs", type=Path, default=None,
                        help="a preference data folder (pairs and requests, or parts of them) for the energies")
    parser.add_argument("--samples", type=positive_int, default=8, help="M chunks per request and policy")
    parser.add_argument("--seed", type=int, default=0, help="seeds the common noise")
    parser.add_argument("--unbounded", action="store_true",
                        help="map the chunks without the IK's stream bound (what a stage ranked with rank_unbounded optimizes)")
    parser.add_argument("--out", type=Path, default=None, help="write the comparison as JSON here")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    reference, policy = load_bundle(args.reference, robot=args.robot), load_bundle(args.policy, robot=args.robot)
    requests = held_out_requests(reference, args.requests, args.record_episodes)
    robot = robots.load_robot(args.robot)
    ik = ChunkIK(robot, policy_ik_config(args.robot))
    scores = [score_requests(b.policy, requests, ik, b.normalizer, samples=args.samples, seed=args.seed,
                             bounded=not args.unbounded) for b in (reference, policy)]  # fmt: skip
    result = compare_offline(*scores, requests.episode)
    if args.pairs is not None:
        pair_requests, pairs = load_parts(args.pairs)
        energies = {name: list(pair_energies(b.policy, pairs, pair_requests))
                    for name, b in (("reference", reference), ("policy", policy))}  # fmt: skip
        result = OfflineComparison(**{**result.__dict__, "energies": energies})
    print(comparison_table(result, (args.reference.name, args.policy.name)))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(asdict(result), indent=2) + "\n")


if __name__ == "__main__":
    main()
