"""A trained ChunkPolicy as the executor's chunk source.

At each request the source observes the scene, keeps the last T observations (one per request,
so the executor's horizon s must equal the layout's history stride), builds a one-request
PolicyBatch exactly as `bicpo_wbc.train.batches` builds training pairs, samples a chunk and
returns it de-normalized in the layout's action space (numpy float64, (H, d_a)).
"""

from __future__ import annotations

from collections import deque

import numpy as np
import torch

import robots
from bicpo_wbc.executor import ChunkRequest
from bicpo_wbc.sim.observations import observe
from bicpo_wbc.sim.scenes import Scene
from bicpo_wbc.train.batches import Normalizer, PairLayout
from controllers.ik import IKConfig
from controllers.task_space import task_space_chunk
from policies.base import ChunkPolicy, PolicyBatch
from policies.encoders import WordTokenizer


#: Tracking tolerances of the safety layer for a learned policy's chunks (m, rad): its waypoints
#: are approximate, so a waypoint counts as infeasible only when the IK misses it by more than
#: this. The safety invariants (limits, velocity bound, collisions) do not depend on them.
POLICY_POSITION_TOLERANCE = 0.02
POLICY_ORIENTATION_TOLERANCE = 0.2


def policy_ik_config(suite: str) -> IKConfig:
    """The IK configuration that maps a learned policy's chunks in `suite`: the robot's own
    (`IKConfig.for_robot`) with the policy tracking tolerances."""
    return IKConfig.for_robot(
        robots.robot_spec(suite),
        position_tolerance=POLICY_POSITION_TOLERANCE,
        orientation_tolerance=POLICY_ORIENTATION_TOLERANCE,
    )


class PolicySource:
    """Chunks from a policy for one instruction in one scene.

    Args:
        policy: the trained policy (put in eval mode here).
        scene: the scene it acts in (observed at every request).
        instruction: the instruction text.
        tokenizer, normalizer, layout: as used in training.
        seed: seeds the sampling noise.
        handoff_active: False for a policy trained with zero handoff features (BICPO-VLA without
            its continuation stage): it then gets zeros here too.
    """

    def __init__(
        self,
        policy: ChunkPolicy,
        scene: Scene,
        instruction: str,
        tokenizer: WordTokenizer,
        normalizer: Normalizer,
        layout: PairLayout,
        *,
        seed: int = 0,
        handoff_active: bool = True,
    ):
        self.policy = policy.eval()
        self.scene = scene
        self.robot = scene.robot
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

    def batch(self, request: ChunkRequest) -> PolicyBatch:
        """Observe the scene, extend the history, and build the one-request PolicyBatch."""
        obs = observe(self.scene)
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
    bundle, scene: Scene, instruction: str, *, seed: int = 0, source_class: type = PolicySource, **kwargs
) -> PolicySource:
    """The PolicySource (or a subclass's, with its extra keyword arguments) of a loaded
    `bicpo_wbc.train.bundle.Bundle`."""
    return source_class(
        bundle.policy,
        scene,
        instruction,
        bundle.tokenizer,
        bundle.normalizer,
        bundle.layout,
        seed=seed,
        handoff_active=bundle.handoff_active,
        **kwargs,
    )
