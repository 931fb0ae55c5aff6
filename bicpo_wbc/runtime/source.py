"""A trained ChunkPolicy as the executor's chunk source, on a simulated or a real arm.

At each request the source calls its observation function (`() -> Observation`: in the lab
`bicpo_wbc.sim.observations.scene_observer(scene)`, on a robot the arm's state and the
perception's object tokens), keeps the last T observations (one per request, so the executor's
horizon s must equal the layout's history stride), builds a one-request PolicyBatch exactly as
`bicpo_wbc.train.batches` builds training pairs (same `bicpo_wbc.runtime.features`), samples a
chunk and returns it de-normalized in the layout's action space (numpy float64, (H, d_a)).
"""

from __future__ import annotations

from collections import deque

import numpy as np
import torch

import robots
from bicpo_wbc.runtime.bundle import Bundle, BundleError
from bicpo_wbc.runtime.executor import ChunkRequest
from bicpo_wbc.runtime.features import Normalizer, PairLayout
from bicpo_wbc.runtime.observation import Observation, ObservationError, Observer
from controllers.ik import IKConfig
from controllers.task_space import task_space_chunk
from policies.base import ChunkPolicy, PolicyBatch
from policies.encoders import WordTokenizer
from robots.model import Robot


#: Tracking tolerances of the safety layer for a learned policy's chunks (m, rad): its waypoints
#: are approximate, so a waypoint counts as infeasible only when the IK misses it by more than
#: this. The safety invariants (limits, velocity bound, collisions) do not depend on them.
POLICY_POSITION_TOLERANCE = 0.02
POLICY_ORIENTATION_TOLERANCE = 0.2
#: `IKConfig.stream_acceleration` for a learned policy's chunks, chosen on the dev seeds
#: (docs/NOTES.md): a chunk that starts off the commands' pose or reverses their motion is
#: bent into a stream the servo can follow, mapped from the last command it continues.
POLICY_STREAM_ACCELERATION = 0.5


def policy_ik_config(suite: str, **overrides) -> IKConfig:
    """The IK configuration that maps a learned policy's chunks in `suite`: the robot's own
    (`IKConfig.for_robot`) with the policy tracking tolerances, mapped from the last outgoing
    command (`seed` "command") under the stream bound POLICY_STREAM_ACCELERATION; then
    `overrides` (IKConfigError for a name that is no IKConfig field)."""
    policy = {"position_tolerance": POLICY_POSITION_TOLERANCE, "orientation_tolerance": POLICY_ORIENTATION_TOLERANCE,
              "seed": "command", "stream_acceleration": POLICY_STREAM_ACCELERATION}  # fmt: skip
    return IKConfig.for_robot(robots.robot_spec(suite), **{**policy, **overrides})


class PolicySource:
    """Chunks from a policy for one instruction on one robot.

    Args:
        policy: the trained policy (put in eval mode here).
        observe: the observation function, called once per request.
        robot: the robot it acts on (its kinematics map joint commands to task space).
        instruction: the instruction text.
        tokenizer, normalizer, layout: as used in training.
        seed: seeds the sampling noise.
        handoff_active: False for a policy trained with zero handoff features (BICPO-VLA without
            its continuation stage): it then gets zeros here too.
    """

    def __init__(
        self,
        policy: ChunkPolicy,
        observe: Observer,
        robot: Robot,
        instruction: str,
        tokenizer: WordTokenizer,
        normalizer: Normalizer,
        layout: PairLayout,
        *,
        seed: int = 0,
        handoff_active: bool = True,
    ):
        self.policy = policy.eval()
        self.observe = observe
        self.robot = robot
        self.layout = layout
        self.alignment = layout.alignment
        self.normalizer = normalizer
        ids, mask = tokenizer.encode([instruction], length=layout.max_instruction)
        self._instruction, self._instruction_mask = ids, mask
        self._history: deque[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = deque(maxlen=layout.history)
        self._generator = torch.Generator().manual_seed(seed)
        self._handoff_scale = 1.0 if handoff_active else 0.0

    def _actions(self, joints: np.ndarray) -> np.ndarray:
        """Joint commands (m, n) in the layout's action space, normalized."""
        actions = task_space_chunk(self.robot, joints) if self.layout.action_space == "task" else joints
        return self.normalizer.actions(actions)

    def _observation(self) -> Observation:
        """The observation now, its shapes checked.

        Raises:
            ObservationError: q or v is not (n,), objects not (N, d_v), object_mask not (N,).
        """
        obs = self.observe()
        n, name = self.robot.spec.n, self.robot.spec.name
        q, v, objects, mask = (np.asarray(x) for x in (obs.q, obs.v, obs.objects, obs.object_mask))
        if q.shape != (n,) or v.shape != (n,):
            raise ObservationError(f"q {q.shape} and v {v.shape}: expected ({n},) each, the {name}'s channels")
        if objects.ndim != 2 or mask.shape != objects.shape[:1]:
            raise ObservationError(f"objects {objects.shape} and object_mask {mask.shape}: expected (N, d_v) and (N,)")
        return obs

    def batch(self, request: ChunkRequest) -> PolicyBatch:
        """Observe, extend the history, and build the one-request PolicyBatch."""
        obs = self._observation()
        proprio = self.layout.proprio_features(np.concatenate([obs.q, obs.v])[None], self.normalizer, self.robot)[0]
        objects = self.normalizer.objects(obs.objects, obs.object_mask)
        self._history.append((objects, obs.object_mask, proprio, request.state.command))
        pad = self.layout.history - len(self._history)
        steps = [self._history[0]] * pad + list(self._history)
        valid = np.array([False] * pad + [True] * len(self._history))
        queued = request.queued if request.queued.shape[0] else request.outgoing
        prefix = self._actions(queued)
        index = np.minimum(np.arange(self.layout.horizon), prefix.shape[0] - 1)  # hold the last action
        as_tensor = lambda x, dtype=torch.float32: torch.as_tensor(np.asarray(x), dtype=dtype)[None]  # noqa: E731
        return PolicyBatch(
            instruction=self._instruction,
            instruction_mask=self._instruction_mask,
            visual=as_tensor([s[0] for s in steps]),
            visual_mask=as_tensor([s[1] for s in steps], torch.bool) & as_tensor(valid, torch.bool)[..., None],
            proprio=as_tensor([s[2] for s in steps]),
            executed=as_tensor([self.normalizer.commands(s[3]) for s in steps]),
            history_mask=as_tensor(valid, torch.bool),
            handoff=as_tensor(self.normalizer.handoff(request.handoff.features) * self._handoff_scale),
            prefix=as_tensor(prefix[index]),
            delay=torch.tensor([request.delay]),
        )

    def __call__(self, request: ChunkRequest) -> np.ndarray:
        """The chunk (H, d_a) for the request, de-normalized, float64."""
        batch = self.batch(request)
        with torch.no_grad():
            chunk = self.policy.sample(self.policy.condition(batch), generator=self._generator)
        return self.normalizer.unnormalize_actions(chunk[0].double().numpy())


def bundle_source(
    bundle: Bundle,
    observe: Observer,
    robot: Robot,
    instruction: str,
    *,
    seed: int = 0,
    source_class: type = PolicySource,
    **kwargs,
) -> PolicySource:
    """The PolicySource (or a subclass's, with its extra keyword arguments) of a loaded bundle,
    observing with `observe` on `robot`.

    Raises:
        BundleError: the bundle was built for another robot.
    """
    if bundle.robot != robot.spec.name:
        raise BundleError(f"a bundle for robot {bundle.robot!r} cannot drive the {robot.spec.name!r}")
    return source_class(
        bundle.policy,
        observe,
        robot,
        instruction,
        bundle.tokenizer,
        bundle.normalizer,
        bundle.layout,
        seed=seed,
        handoff_active=bundle.handoff_active,
        **kwargs,
    )
