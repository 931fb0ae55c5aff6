"""Same-fiber candidate pairs for BICPO's DPO stage (the paper's "Same-fiber candidate pairs" and
"Continuation preference", eq:preference_cost).

    1. bicpo_wbc.train.requests records the reference policy's requests -> RequestBuffer.
    2. sample_candidates draws N chunks per request under the request's one condition chi_{r,k}
       from N seeded noises, and their frozen reference energies, each the mean of
       `energy_draws` native energies at (tau, noise) draws shared by the request's candidates,
       tau on the flow times the policy's sampler visits (`ChunkPolicy.sampling_times`), the
       times DPO scores energies at (bicpo_wbc.train.dpo).
    3. rank_candidates de-normalizes each chunk, maps it through ChunkIK from q_{r+k}, drops the
       invalid ones, drops pairs whose reference energies differ too much, ranks the rest by
       J_cont in joint space and keeps pairs above the margin, with confidence q from the
       margin -> PreferencePairs.

PreferencePairs are stacked numpy arrays written as a RequestBuffer is (requests.save_arrays);
nothing is pickled. Shapes: R requests, N candidates, P pairs, H chunk length, d_a action
dimension, n command channels.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bicpo_wbc.runtime.costs import continuation_costs, prefer
from bicpo_wbc.runtime.features import Normalizer
from bicpo_wbc.runtime.selection import checked_targets
from bicpo_wbc.train.requests import (
    ENERGY_STREAM,
    NOISE_STREAM,
    CandidateError,
    RequestBuffer,
    array_fields,
    check_rows,
    load_arrays,
    save_arrays,
    stream_seed,
)
from controllers.ik import ChunkIK
from controllers.safety import InvalidSeedError
from policies.base import ChunkPolicy

PAIRS_FORMAT = "bicpo-wbc-preference-pairs/1"


# ---------------------------------------------------------------------------------- candidates


@dataclass(frozen=True)
class CandidateConfig:
    """How candidates are drawn and ranked.

    Attributes:
        candidates: N >= 2 chunks per request, from N noises.
        energy_draws: (tau, noise) draws whose mean native energy is a candidate's reference
            energy, the same draws for all of a request's candidates; tau cycles over the
            policy's sampling_times() (cycled_taus).
        energy_window: the reference energies are scored on the handoff window of this many
            chunk entries (`RequestBuffer.handoff_weights`), as a preference stage with the same
            `DPOConfig.handoff_window` scores them; None: on the whole chunk.
        max_energy_gap: a pair is dropped when its reference energies differ by more than this
            fraction of their mean, |E_i - E_j| > gap (E_i + E_j) / 2 (relative, so that one
            value serves policies whose energies have different scales).
        margin: J_cont(A-) - J_cont(A+) must exceed this, rad^2 with the robot's channel
            scales (1 on the Panda's joints): 1e-4 = (0.01 rad)^2, e.g. a handoff jump of 0.01
            rad on one joint against none.
        margin_scale: confidence q = min(1, margin / margin_scale), linear up to q = 1 at a
            margin of 1e-3 rad^2 = (0.032 rad)^2 on one joint, or (0.012 rad)^2 on each of seven.
        lambda_jump, lambda_trend: lambda_0 and lambda_1 of J_cont (eq:preference_cost).
        pairs_per_request: keep at most this many pairs per request, the largest margins first.
        rank_unbounded: rank by the first target the IK maps without its stream bound
            (`IKConfig.stream_acceleration` None): the continuation the policy itself proposes,
            before the safety layer bends it toward the command stream; False: by the target
            the executor sends.
        batch_size: requests per policy call.
        seed: seeds the candidates' noise and the energy draws.
    """

    candidates: int = 4
    energy_draws: int = 4
    energy_window: int | None = None
    max_energy_gap: float = 0.5
    margin: float = 1e-4
    margin_scale: float = 1e-3
    lambda_jump: float = 1.0
    lambda_trend: float = 1.0
    pairs_per_request: int = 1
    rank_unbounded: bool = False
    batch_size: int = 32
    seed: int = 0

    def __post_init__(self) -> None:
        if self.candidates < 2:
            raise CandidateError(f"candidates = {self.candidates}, expected N >= 2")
        for name in ("energy_draws", "pairs_per_request", "batch_size"):
            if getattr(self, name) < 1:
                raise CandidateError(f"{name} = {getattr(self, name)}, expected >= 1")
        for name in ("max_energy_gap", "margin", "lambda_jump", "lambda_trend"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise CandidateError(f"{name} = {getattr(self, name)}, expected finite and >= 0")
        if not (np.isfinite(self.margin_scale) and self.margin_scale > 0):
            raise CandidateError(f"margin_scale = {self.margin_scale}, expected finite and > 0")
        if self.energy_window is not None and self.energy_window < 1:
            raise CandidateError(f"energy_window = {self.energy_window}, expected None or >= 1")


def noise_seed(seed: int, request: int, candidate: int) -> int:
    """The seed of candidate `candidate`'s noise for request `request` under run seed `seed`."""
    return stream_seed(seed, NOISE_STREAM, request, candidate)


def seeded_noise(seed: int, H: int, d_a: int) -> torch.Tensor:
    """The standard normal noise (H, d_a) float32 of a candidate seed (see noise_seed)."""
    return torch.randn((H, d_a), generator=torch.Generator().manual_seed(seed))


def cycled_taus(taus: tuple[float, ...], draws: int, offsets: torch.Tensor) -> torch.Tensor:
    """Flow times (D, P) float64: draw d of row p takes taus[(offsets[p] + d) mod len(taus)], so
    that D draws cover the times evenly (exactly D / len(taus) each when that divides)."""
    grid = torch.tensor(taus, dtype=torch.float64)
    index = (offsets[None, :] + torch.arange(draws)[:, None]) % len(taus)
    return grid[index]


def energy_draws(
    seed: int, request: int, draws: int, H: int, d_a: int, taus: tuple[float, ...]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Request `request`'s shared draws: tau (draws,) float32 cycled over `taus` from a seeded
    offset (cycled_taus) and noise (draws, H, d_a)."""
    generator = torch.Generator().manual_seed(stream_seed(seed, ENERGY_STREAM, request))
    offset = torch.randint(len(taus), (1,), generator=generator)
    tau = cycled_taus(taus, draws, offset)[:, 0].float()
    return tau, torch.randn((draws, H, d_a), generator=generator)


@dataclass(frozen=True)
class Candidates:
    """N candidates per request (R requests).

    Attributes:
        chunks: (R, N, H, d_a) float32 normalized chunks, as the policy generated them.
        seeds: (R, N) int64 the seeds of their noise (noise_seed, seeded_noise).
        energies: (R, N) float64 frozen reference energies (mean native energy over the draws).
        config: the CandidateConfig they were drawn with.
        energy_taus: the flow times the energies' draws cycled over (the policy's sampling_times()).
    """

    chunks: np.ndarray
    seeds: np.ndarray
    energies: np.ndarray
    config: CandidateConfig
    energy_taus: tuple[float, ...]


@torch.no_grad()  # not inference_mode: RTC's guidance differentiates through the network
def sample_candidates(
    policy: ChunkPolicy, requests: RequestBuffer, config: CandidateConfig = CandidateConfig()
) -> Candidates:
    """Sample config.candidates chunks per request from the (reference) policy, put in eval
    mode, under one condition per request, and their reference energies (see CandidateConfig)."""
    policy.eval()
    N, D = config.candidates, config.energy_draws
    H, d_a = requests.prefix.shape[1:]
    times = tuple(float(t) for t in policy.sampling_times())
    chunks, seeds, energies = [], [], []
    for start in range(0, len(requests), config.batch_size):
        index = np.arange(start, min(start + config.batch_size, len(requests)))
        rows = np.repeat(index, N)  # (B N,): request b's N candidates share its condition
        condition = policy.condition(requests.batch(rows))
        seed = np.array([noise_seed(config.seed, r, j) for r in index for j in range(N)], dtype=np.int64)
        noise = torch.stack([seeded_noise(int(s), H, d_a) for s in seed])
        chunk = policy.sample(condition, noise=noise)
        taus, noises = zip(*(energy_draws(config.seed, r, D, H, d_a, times) for r in index))
        tau = torch.stack(taus).repeat_interleave(N, dim=0)  # (B N, D)
        eps = torch.stack(noises).repeat_interleave(N, dim=0)  # (B N, D, H, d_a)
        weights = requests.handoff_weights(rows, config.energy_window)
        energy = torch.stack([policy.energy(condition, chunk, tau[:, d], eps[:, d], weights) for d in range(D)]).mean(0)
        chunks.append(chunk.reshape(len(index), N, H, d_a).numpy())
        seeds.append(seed.reshape(len(index), N))
        energies.append(energy.double().reshape(len(index), N).numpy())
    return Candidates(np.concatenate(chunks), np.concatenate(seeds), np.concatenate(energies), config, times)


# ---------------------------------------------------------------------------------- pairs


@dataclass(frozen=True)
class PreferencePairs:
    """Ranked same-condition pairs (P rows): A+ is preferred over A-.

    Attributes:
        request: (P,) int64 the row of the RequestBuffer both came from.
        preferred_seed, rejected_seed: (P,) int64 the seeds of their noise (seeded_noise).
        preferred, rejected: (P, H, d_a) float32 normalized chunks A+ and A-.
        preferred_cost, rejected_cost: (P,) float64 J_cont of each (eq:preference_cost), rad^2.
        confidence: (P,) float64 q = min(1, margin / margin_scale) in (0, 1].
        preferred_energy, rejected_energy: (P,) float64 their frozen reference energies.
        meta: the CandidateConfig (as a dict), the counts of what ranking dropped, the request
            count, "energy_taus", the flow times the energies were scored at, and
            "energy_window", the handoff window they were scored on (None: the whole chunk).
    """

    request: np.ndarray
    preferred_seed: np.ndarray
    rejected_seed: np.ndarray
    preferred: np.ndarray
    rejected: np.ndarray
    preferred_cost: np.ndarray
    rejected_cost: np.ndarray
    confidence: np.ndarray
    preferred_energy: np.ndarray
    rejected_energy: np.ndarray
    meta: dict[str, Any]

    def __post_init__(self) -> None:
        check_rows("PreferencePairs", array_fields(self))
        if self.preferred.shape != self.rejected.shape or self.preferred.ndim != 3:
            shapes = f"preferred {self.preferred.shape} and rejected {self.rejected.shape}"
            raise CandidateError(f"{shapes}: expected (P, H, d_a) both")

    def __len__(self) -> int:
        return self.request.shape[0]

    @property
    def margin(self) -> np.ndarray:
        """(P,) J_cont(A-) - J_cont(A+) > 0."""
        return self.rejected_cost - self.preferred_cost

    @classmethod
    def concatenate(cls, parts: list["PreferencePairs"], requests: list[int]) -> "PreferencePairs":
        """The pairs of several request buffers as pairs of their concatenation
        (RequestBuffer.concatenate, same order): part i's request rows shift by the requests of
        the parts before it (`requests`, one count per part). meta: the first part's config and
        energy taus, the dropped counts and requests summed.

        Raises:
            CandidateError: no parts, a count per part missing, or parts scored at other taus or
                on other handoff windows.
        """
        if not parts or len(parts) != len(requests):
            raise CandidateError(f"{len(parts)} pair parts with {len(requests)} request counts: expected >= 1, equal")
        taus = {tuple(p.meta.get("energy_taus", ())) for p in parts}
        if len(taus) > 1:
            raise CandidateError(f"pair parts scored at different flow times {sorted(taus)}")
        windows = {p.meta.get("energy_window") for p in parts}
        if len(windows) > 1:
            raise CandidateError(f"pair parts scored on different handoff windows {windows}")
        offsets = np.concatenate([[0], np.cumsum(requests)[:-1]]).astype(np.int64)
        arrays = {k: np.concatenate([getattr(p, k) for p in parts]) for k in array_fields(parts[0])}
        arrays["request"] = np.concatenate([p.request + offset for p, offset in zip(parts, offsets)])
        dropped = {k: sum(p.meta["dropped"][k] for p in parts) for k in parts[0].meta["dropped"]}
        meta = {**parts[0].meta, "dropped": dropped, "requests": int(sum(requests))}
        return cls(**arrays, meta=meta)

    def save(self, path: str | Path) -> Path:
        """Write the directory `path` (arrays.safetensors + meta.json); returns it."""
        return save_arrays(path, array_fields(self), {"format": PAIRS_FORMAT, **self.meta})

    @classmethod
    def load(cls, path: str | Path) -> "PreferencePairs":
        """Read pairs written by `save`, or raise CandidateError naming the file."""
        arrays, meta = load_arrays(path, PAIRS_FORMAT)
        meta.pop("format")
        try:
            return cls(**arrays, meta=meta)
        except TypeError as exc:
            raise CandidateError(f"{Path(path)}: corrupt preference pairs ({exc})") from exc


def join_parts(parts: list[tuple[RequestBuffer, PreferencePairs]]) -> tuple[RequestBuffer, PreferencePairs]:
    """One (requests, pairs) of several, in order: the buffers concatenated, the pairs' request
    rows shifted to match (PreferencePairs.concatenate)."""
    buffers = [requests for requests, _ in parts]
    pairs = PreferencePairs.concatenate([p for _, p in parts], [len(b) for b in buffers])
    return RequestBuffer.concatenate(buffers), pairs


def load_parts(path: str | Path) -> tuple[RequestBuffer, PreferencePairs]:
    """The requests and pairs of a preference data folder: `requests/` and `pairs/`, or the
    parts `part-XXXX/` (each holding both) joined in order (join_parts).

    Raises:
        CandidateError: the folder holds neither.
    """
    path = Path(path)
    if (path / "pairs" / "meta.json").is_file():
        return RequestBuffer.load(path / "requests"), PreferencePairs.load(path / "pairs")
    parts = sorted(p for p in path.glob("part-*") if (p / "pairs" / "meta.json").is_file())
    if not parts:
        raise CandidateError(f"{path}: neither pairs/ nor part-*/pairs/")
    return join_parts([(RequestBuffer.load(p / "requests"), PreferencePairs.load(p / "pairs")) for p in parts])


def map_candidate(
    ik: ChunkIK, requests: RequestBuffer, request: int, chunk: np.ndarray, normalizer: Normalizer, *,
    bounded: bool = True,
) -> np.ndarray | None:  # fmt: skip
    """The joint targets (H - skip, n) of a normalized candidate chunk (H, d_a) for request
    `request`, mapped by ChunkIK from q_{r+k} or u_{r+k-1} (the executor's choice,
    `ChunkIK.handoff_seed`) after skipping the entries that execute before the handoff, under
    the IK's stream bound from the outgoing step (`ChunkIK.handoff_step`) or, `bounded` False,
    without it; None when the candidate is invalid: non-finite, degenerate, an infeasible
    waypoint, or unsafe (a waypoint that had to hold its previous target, `Clamp.HOLD`).

    Raises:
        InvalidSeedError: the request's seed is not a safe one.
    """
    if not np.isfinite(chunk).all():
        return None
    actions = normalizer.unnormalize_actions(chunk.astype(np.float64))[requests.skip(request):]
    before_last, command = requests.outgoing[request]  # u_{r+k-2}, u_{r+k-1}
    return checked_targets(ik, actions, requests.handoff_q[request], requests.action_space, command,
                           before_last if bounded else None)  # fmt: skip


@dataclass(frozen=True)
class _Pair:
    """One kept preference of a request: candidate indices and their costs (rad^2)."""

    request: int
    plus: int
    minus: int
    plus_cost: float
    minus_cost: float

    @property
    def margin(self) -> float:
        return self.minus_cost - self.plus_cost


def _request_pairs(
    r: int, candidates: Candidates, requests: RequestBuffer, ik: ChunkIK, normalizer: Normalizer, dropped: dict
) -> list[_Pair]:
    """Request r's preferences, the largest margins first, at most pairs_per_request; `dropped`
    counts what was left out."""
    config, energy = candidates.config, candidates.energies[r]
    N = candidates.chunks.shape[1]
    try:
        bounded = not config.rank_unbounded
        targets = [map_candidate(ik, requests, r, candidates.chunks[r, j], normalizer, bounded=bounded)
                   for j in range(N)]  # fmt: skip
    except InvalidSeedError:
        dropped["unsafe_seed_requests"] += 1
        return []
    valid = [j for j in range(N) if targets[j] is not None and np.isfinite(energy[j])]
    dropped["invalid_candidates"] += N - len(valid)
    if len(valid) < 2:
        return []
    first = np.stack([targets[j][0] for j in valid])  # a_0 of each valid candidate (len(valid), n)
    scales = ik.spec.channel_scales
    costs = continuation_costs(first, requests.outgoing[r], scales, config.lambda_jump, config.lambda_trend)
    cost = dict(zip(valid, costs.total.tolist()))  # eq:preference_cost: J_cont per valid candidate
    found = []
    for a, i in enumerate(valid):
        for j in valid[a + 1 :]:
            if abs(energy[i] - energy[j]) > config.max_energy_gap * 0.5 * (energy[i] + energy[j]):
                dropped["energy_gap_pairs"] += 1
                continue
            preference = prefer(cost[i], cost[j], config.margin)
            if preference is None:
                dropped["margin_pairs"] += 1
                continue
            plus, minus = (i, j)[preference.preferred], (i, j)[preference.rejected]
            found.append(_Pair(r, plus, minus, cost[plus], cost[minus]))
    found.sort(key=lambda pair: -pair.margin)
    dropped["surplus_pairs"] += max(0, len(found) - config.pairs_per_request)
    return found[: config.pairs_per_request]


def rank_candidates(
    candidates: Candidates, requests: RequestBuffer, ik: ChunkIK, normalizer: Normalizer
) -> PreferencePairs:
    """Preference pairs from sampled candidates (eq:preference_cost; see CandidateConfig).

    Per request: the valid candidates (map_candidate; without the IK's stream bound under
    `rank_unbounded`) get J_cont from their first joint target a_0 and the outgoing
    (u_{r+k-2}, u_{r+k-1}) with the robot's channel scales; each pair of
    valid candidates whose reference energies are within max_energy_gap and whose costs differ by
    more than the margin is a preference, and the pairs_per_request with the largest margins
    are kept. A request whose seed is not a safe IK seed yields none. meta["dropped"] counts
    what was left out.
    """
    config = candidates.config
    if candidates.chunks.shape[0] != len(requests):
        raise CandidateError(f"candidates for {candidates.chunks.shape[0]} requests, "
                             f"but the buffer holds {len(requests)}")  # fmt: skip
    dropped = dict(unsafe_seed_requests=0, invalid_candidates=0, energy_gap_pairs=0, margin_pairs=0, surplus_pairs=0)
    kept: list[_Pair] = []
    for r in range(len(requests)):
        kept += _request_pairs(r, candidates, requests, ik, normalizer, dropped)
    r = np.array([pair.request for pair in kept], dtype=np.int64)
    plus = np.array([pair.plus for pair in kept], dtype=np.int64)
    minus = np.array([pair.minus for pair in kept], dtype=np.int64)
    margin = np.array([pair.margin for pair in kept], dtype=np.float64)
    return PreferencePairs(
        request=r,
        preferred_seed=candidates.seeds[r, plus],
        rejected_seed=candidates.seeds[r, minus],
        preferred=candidates.chunks[r, plus],
        rejected=candidates.chunks[r, minus],
        preferred_cost=np.array([pair.plus_cost for pair in kept], dtype=np.float64),
        rejected_cost=np.array([pair.minus_cost for pair in kept], dtype=np.float64),
        confidence=np.minimum(1.0, margin / config.margin_scale),
        preferred_energy=candidates.energies[r, plus],
        rejected_energy=candidates.energies[r, minus],
        meta={"config": asdict(config), "dropped": dropped, "requests": len(requests),
              "energy_taus": list(candidates.energy_taus), "energy_window": config.energy_window},  # fmt: skip
    )


def build_preference_pairs(
    policy: ChunkPolicy,
    requests: RequestBuffer,
    ik: ChunkIK,
    normalizer: Normalizer,
    config: CandidateConfig = CandidateConfig(),
) -> PreferencePairs:
    """sample_candidates from the reference policy, then rank_candidates."""
    return rank_candidates(sample_candidates(policy, requests, config), requests, ik, normalizer)
