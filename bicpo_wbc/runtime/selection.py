"""Best-of-N selection at inference: N same-condition candidates, the smoothest valid one executes.

For one request the source samples N chunks for the same condition (one batch of N copies of
the request's PolicyBatch, the noise drawn from the source's generator), maps each from the
rolled handoff (the setpoint q_{r+k} or the last outgoing command u_{r+k-1}, as the IK's
`IKConfig.seed` says) with the executor's IK (`ChunkIK.solve` in task space,
`ChunkIK.project` in joint space, after skipping the entries that execute before the handoff),
and scores its first joint target a_0 against the request's last two outgoing commands:

    J_cont = J_jump + J_trend       eq:preference_cost, lambda_0 = lambda_1 = 1, W the channel scales

as the offline measure scores a sample (`bicpo_wbc.offline.score_requests`) and the preference
stage ranks candidates (`bicpo_wbc.train.candidates`). A candidate is invalid where its mapping
is: non-finite, a degenerate chunk, an infeasible waypoint, or an unsafe one (a waypoint that had
to hold its previous target, `Clamp.HOLD`). The valid candidate of lowest J_cont is returned;
invalid ones are never chosen. When all N are invalid (or the handoff is no safe seed), candidate 0
is returned, as the plain source would return its one chunk: the executor's own mapper then
decides whether it runs. It is the online upper bound that a preference stage distils offline.

The skipped entries are those of the simulated delay: k for a source aligned to the request
cycle, none for one aligned to the handoff. In wall-clock mode a chunk that arrives late has more
entries skipped by the executor than were scored here.

Shapes: N candidates, H chunk length, d_a action dimension, n command channels.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np
import torch

from bicpo_wbc.errors import BicpoError
from bicpo_wbc.runtime.costs import continuation_costs
from bicpo_wbc.runtime.executor import ChunkRequest
from bicpo_wbc.runtime.source import PolicySource
from controllers.ik import ChunkIK
from controllers.safety import Clamp, InvalidChunkError, InvalidSeedError
from policies.base import PolicyBatch


class SelectionError(BicpoError, ValueError):
    """A bad selection argument: fewer than one candidate, an IK for another robot, candidates
    of the wrong shape."""


@dataclass(frozen=True)
class Selection:
    """What one request's selection saw.

    Attributes:
        costs: (N,) J_cont of each candidate's a_0, rad^2; inf where the candidate is invalid.
        valid: (N,) bool, the candidate mapped to safe joint targets.
        chosen: the index of the returned candidate: the valid one of lowest J_cont (the first
            of equal ones), or 0 when none is valid.
    """

    costs: np.ndarray
    valid: np.ndarray
    chosen: int


def checked_targets(
    ik: ChunkIK,
    actions: np.ndarray,
    seed: np.ndarray,
    space: str,
    command: np.ndarray | None = None,
    before_last: np.ndarray | None = None,
) -> np.ndarray | None:
    """The joint targets (H', n) that ChunkIK maps the de-normalized actions (H', d_a) of the
    layout's action `space` ("task" or "joint") to from the handoff setpoint `seed` (n,) or the
    last outgoing command `command` (n,), as the executor's mapper chooses
    (`ChunkIK.handoff_seed`), continuing the step from `before_last` (n,) u_{r+k-2} to
    `command` (`ChunkIK.handoff_step`), or None when they are invalid (see the module docstring).

    Raises:
        InvalidSeedError: the chosen seed is not a safe IK seed.
    """
    if not np.isfinite(actions).all():
        return None
    solve = ik.solve if space == "task" else ik.project
    try:
        result = solve(actions, ik.handoff_seed(seed, command), ik.handoff_step(command, before_last))
    except InvalidChunkError:  # NonFiniteInputError included; InvalidSeedError is not one
        return None
    unsafe = any(report.flags & Clamp.HOLD for report in result.reports)
    if not result.valid or unsafe or not np.isfinite(result.targets).all():
        return None
    return result.targets


def select_candidate(
    chunks: np.ndarray, request: ChunkRequest, ik: ChunkIK, space: str, skip: int
) -> Selection:  # fmt: skip
    """Score N de-normalized candidate chunks (N, H, d_a) for `request` and pick one (`Selection`):
    each mapped from the request's handoff after its first `skip` entries, its a_0 scored by
    J_cont against the request's outgoing commands (k >= 2 of them).

    Raises:
        SelectionError: chunks not (N, H, d_a) with N >= 1 and H > skip.
        CostError: fewer than two outgoing commands (no trend is defined).
    """
    chunks = np.asarray(chunks, dtype=np.float64)
    if chunks.ndim != 3 or chunks.shape[0] < 1 or chunks.shape[1] <= skip:
        raise SelectionError(f"candidates of shape {chunks.shape}: expected (N >= 1, H > {skip}, d_a)")
    costs = np.full(chunks.shape[0], np.inf)
    valid = np.zeros(chunks.shape[0], dtype=bool)
    handoff = request.handoff.handoff
    scales = ik.spec.channel_scales
    for j, chunk in enumerate(chunks):
        try:
            targets = checked_targets(ik, chunk[skip:], handoff.q, space, handoff.command, request.handoff.before_last)
        except InvalidSeedError:  # an unsafe handoff state: the IK maps no candidate from it
            break
        if targets is None:
            continue
        costs[j] = float(continuation_costs(targets[0], request.outgoing, scales).total)
        valid[j] = True
    chosen = int(np.argmin(costs)) if valid.any() else 0
    return Selection(costs, valid, chosen)


def repeat_batch(batch: PolicyBatch, copies: int) -> PolicyBatch:
    """The batch with each request repeated `copies` times along the batch axis (B * copies)."""
    repeated = {f.name: getattr(batch, f.name) for f in fields(batch)}
    return replace(batch, **{k: v.repeat_interleave(copies, 0) for k, v in repeated.items() if v is not None})


class BestOfSource(PolicySource):
    """A PolicySource that executes the best of `candidates` same-condition samples by J_cont
    (module docstring). Build it with `bicpo_wbc.runtime.bundle_source(bundle, observe, robot,
    instruction, source_class=BestOfSource, ik=ik, candidates=8)`.

    Args:
        *args, **kwargs: those of PolicySource.
        ik: the IK the executor maps chunks with (the same configuration and work-cell table as
            its mapper, e.g. the ChunkIK whose `mapper` it runs).
        candidates: N >= 1; with N = 1 the chunks are those of the plain PolicySource.

    Attributes:
        last: the Selection of the latest request (None before the first).

    Raises:
        SelectionError: candidates < 1, or an IK for another robot.
    """

    def __init__(self, *args, ik: ChunkIK, candidates: int, **kwargs):
        super().__init__(*args, **kwargs)
        if candidates < 1:
            raise SelectionError(f"candidates = {candidates}: expected at least 1")
        if ik.spec.name != self.robot.spec.name:
            raise SelectionError(f"an IK for the {ik.spec.name!r} cannot select chunks for the {self.robot.spec.name!r}")
        self.ik = ik
        self.candidates = candidates
        self.last: Selection | None = None

    def __call__(self, request: ChunkRequest) -> np.ndarray:
        """The chosen candidate (H, d_a), de-normalized, float64."""
        batch = repeat_batch(self.batch(request), self.candidates)
        with torch.no_grad():
            chunks = self.policy.sample(self.policy.condition(batch), generator=self._generator)
        chunks = self.normalizer.unnormalize_actions(chunks.double().numpy())
        skip = request.delay if self.alignment == "request" else 0
        self.last = select_candidate(chunks, request, self.ik, self.layout.action_space, skip)
        return chunks[self.last.chosen]
