"""Episodes: one instruction or a chain of them, executed through the asynchronous executor.

`run_episode` runs a chunk source (a new one per instruction, from `source_factory`) on the
scene's servo through `AsyncExecutor`, checks the instruction's success predicate after every
control cycle, and moves on to the next instruction of a chain as soon as one succeeds (within
the same executor run: the robot does not stop between instructions). It stops at the first
instruction that has not succeeded within `max_seconds`, or after the last one.

Early stop: the episode's per-cycle callback ends the executor run (its true return value) at
the cycle the last instruction succeeded or an instruction ran out of time.

Recording (`record=True`) gives one `bicpo_wbc.data.Episode` per instruction run, one row per
control cycle t:
    state         [q; v] measured at the start of cycle t (`bicpo_wbc.sim.observe`), (2n,)
    objects       the object tokens at the start of cycle t, flattened, (MAX_OBJECTS * TOKEN_DIM,)
    action        the joint command executed in cycle t, (n,)
    task_action   the task-space action of that command: `controllers.task_space.task_space_chunk` of the
                  executed joint command (forward kinematics and the commanded gripper opening),
                  so it is defined for every cycle, holds and fallbacks included, (d_a,)
    servo_*       the servo setpoint state at the start of cycle t (before `execute`), (n,) each;
                  rolling it through action[t : t+k] gives the recorded servo state at t + k.

`make_expert_episode(seed, suite)` records one scripted-expert demonstration, and
`make_scene_instruction_episode((seed, variant), suite)` one of several instructions in the same
scene; they are module-level functions, so `bicpo_wbc.data.generate_episodes` can run them in
worker processes.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from bicpo_wbc.data import Episode
from bicpo_wbc.errors import BicpoError
from bicpo_wbc.runtime.executor import (
    AsyncExecutor,
    ChunkMapper,
    ChunkSource,
    DelaySchedule,
    ExecutionLog,
    FixedDelay,
)
from bicpo_wbc.runtime.handoff_merge import Merge
from bicpo_wbc.sim import (
    Scene,
    Task,
    TaskError,
    feasible_tasks,
    make_scene,
    observe,
    sample_task,
)
from bicpo_wbc.sim.experts import ExpertConfig, make_expert
from controllers.ik import ChunkIK, IKConfig
from controllers.task_space import task_space_chunk
from controllers.timing import ServoState

#: A source factory: (scene, task, rng) -> the chunk source that carries out the task.
SourceFactory = Callable[[Scene, Task, np.random.Generator], ChunkSource]


class EpisodeError(BicpoError, ValueError):
    """Bad arguments to an episode: an empty chain, a non-positive budget, mixed alignments."""


@dataclass(frozen=True)
class EpisodeResult:
    """What one episode did.

    Attributes:
        tasks: the instructions, in order.
        success: (len(tasks),) whether each succeeded (False for those never started).
        depth: instructions that succeeded in a row from the first (the chain length reached).
        seconds: simulated time each started instruction ran until it succeeded or ran out, s.
        jump, trend: mean J_jump and J_trend over the episode's handoffs.
        log: the executor's log (the run ends at the episode's last cycle).
        episodes: one recorded Episode per started instruction (record=True), else empty.
    """

    tasks: tuple[Task, ...]
    success: tuple[bool, ...]
    depth: int
    seconds: tuple[float, ...]
    jump: float
    trend: float
    log: ExecutionLog
    episodes: tuple[Episode, ...] = ()


@dataclass
class _Recorder:
    """Per-cycle rows of the Episode columns, the observation and servo state at cycle starts."""

    state: list = field(default_factory=list)
    objects: list = field(default_factory=list)
    action: list = field(default_factory=list)
    servo: list = field(default_factory=list)

    def observe(self, scene: Scene, servo: ServoState) -> None:
        obs = observe(scene)
        self.state.append(np.concatenate([obs.q, obs.v]))
        self.objects.append(obs.objects.reshape(-1))
        self.servo.append((servo.q.copy(), servo.v.copy(), servo.a.copy(), servo.command.copy()))

    def episode(self, scene: Scene, task: Task, start: int, stop: int, success: bool, seed: int) -> Episode:
        """The Episode of cycles start..stop-1."""
        action = np.array(self.action[start:stop])
        servo = [np.array(column) for column in zip(*self.servo[start:stop])]
        return Episode(
            instruction=task.instruction,
            state=np.array(self.state[start:stop]),
            objects=np.array(self.objects[start:stop]),
            action=action,
            task_action=task_space_chunk(scene.robot, action),
            servo_q=servo[0],
            servo_v=servo[1],
            servo_a=servo[2],
            servo_command=servo[3],
            success=success,
            seed=seed,
        )


class _Chain:
    """The episode's chunk source and per-cycle callback: it runs the current instruction's
    source, checks success after each cycle and switches or stops."""

    def __init__(self, scene, tasks, factory, servo, max_cycles, rng, recorder, after_cycle):
        self.scene, self.tasks, self.factory = scene, tasks, factory
        self.servo, self.max_cycles, self.rng, self.recorder = servo, max_cycles, rng, recorder
        self.after_cycle = after_cycle
        self.index = 0
        self.success = [False] * len(tasks)
        self.starts = [0]  # first cycle of each started instruction
        self.stop: int | None = None  # the episode's last cycle
        self._source = factory(scene, tasks[0], rng)
        self.alignment = self._source.alignment
        self._start_poses = scene.poses()

    def __call__(self, request) -> np.ndarray:
        return self._source(request)

    def on_cycle(self, cycle: int) -> bool:
        """Record, check the instruction, and say whether the episode is over."""
        if self.after_cycle is not None:
            self.after_cycle(cycle)
        if self.recorder is not None:
            self.recorder.action.append(self.servo.state.command.copy())
            self.recorder.observe(self.scene, self.servo.state)
        task = self.tasks[self.index]
        if task.success(self.scene, self._start_poses):
            self.success[self.index] = True
            self.index += 1
            if self.index == len(self.tasks):
                self.stop = cycle
                return True
            self.starts.append(cycle + 1)
            self._start_poses = self.scene.poses()
            self._source = self.factory(self.scene, self.tasks[self.index], self.rng)
            if self._source.alignment != self.alignment:
                raise EpisodeError(
                    f"sources of one episode must share an alignment, got {self.alignment!r} and "
                    f"{self._source.alignment!r}"
                )
        elif cycle + 1 - self.starts[-1] >= self.max_cycles:
            self.stop = cycle
            return True
        return False


def run_episode(
    scene: Scene,
    task_or_chain: Task | Sequence[Task],
    source_factory: SourceFactory,
    mapper: ChunkMapper,
    delay: DelaySchedule,
    horizon: int,
    max_seconds: float,
    rng: np.random.Generator,
    record: bool = False,
    seed: int = 0,
    *,
    merge: Merge | None = None,
    wallclock: bool = False,
    on_cycle: Callable[[int], None] | None = None,
) -> EpisodeResult:
    """Run one instruction, or a chain, from the scene's current state.

    Args:
        scene: the scene, in the state the instructions were sampled in (not reset here).
        task_or_chain: an instruction or a sequence of them.
        source_factory: (scene, task, rng) -> the chunk source for one instruction; called anew
            for each instruction of a chain, when the previous one succeeds.
        mapper: the safety layer from chunks to joint targets (e.g. ChunkIK(...).mapper("task")).
        delay: the executor's delay schedule (k).
        horizon: s, control cycles between requests.
        max_seconds: the time each instruction gets, s of simulated time.
        rng: passed to the source factory.
        record: also record one Episode per started instruction (see the module docstring).
        seed: stored in the recorded Episodes.
        merge: how new chunks join the queued commands (default: replace).
        wallclock: run the executor in wall-clock mode (the measured latency sets k).
        on_cycle: also called after every cycle (e.g. to render a frame).

    Raises:
        EpisodeError: an empty chain or max_seconds <= 0.
    """
    tasks = (task_or_chain,) if isinstance(task_or_chain, Task) else tuple(task_or_chain)
    if not tasks:
        raise EpisodeError("an episode needs at least one instruction")
    if not max_seconds > 0:
        raise EpisodeError(f"max_seconds must be > 0, got {max_seconds}")
    period = scene.robot.spec.control_period
    max_cycles = max(1, math.ceil(max_seconds / period - 1e-9))
    servo = scene.servo
    recorder = None
    if record:
        recorder = _Recorder()
        recorder.observe(scene, servo.state)
    chain = _Chain(scene, tasks, source_factory, servo, max_cycles, rng, recorder, on_cycle)
    executor = AsyncExecutor(servo, chain, mapper, delay, horizon, on_cycle=chain.on_cycle, merge=merge)
    log = executor.run(max_cycles * len(tasks), wallclock=wallclock)
    if chain.stop is None:  # the budget ran out on the last cycle's check
        chain.stop = log.cycles - 1
    started = len(chain.starts)
    ends = chain.starts[1:] + [chain.stop + 1]
    seconds = tuple((end - start) * period for start, end in zip(chain.starts, ends))
    episodes = ()
    if recorder is not None:
        episodes = tuple(
            recorder.episode(scene, tasks[i], chain.starts[i], ends[i], chain.success[i], seed) for i in range(started)
        )
    depth = next((i for i, ok in enumerate(chain.success) if not ok), len(tasks))
    jump, trend = log.mean_costs()
    return EpisodeResult(tasks, tuple(chain.success), depth, seconds, jump, trend, log, episodes)


# ---------------------------------------------------------------------------------- experts


def expert_factory(config: ExpertConfig = ExpertConfig()) -> SourceFactory:
    """A source factory of scripted experts (they use no randomness)."""
    return lambda scene, task, rng: make_expert(scene, task, config)


def sample_task_of_kind(scene: Scene, rng: np.random.Generator, kind: str) -> Task:
    """A feasible instruction of one type in the scene's current state, uniformly among its
    variants.

    Raises:
        TaskError: none of that type is feasible.
    """
    candidates = [task for task in feasible_tasks(scene) if task.kind == kind]
    if not candidates:
        raise TaskError(f"no feasible {kind!r} instruction in this {scene.suite} scene")
    return candidates[rng.integers(len(candidates))]


@functools.cache
def _workbench(suite: str) -> tuple[Scene, ChunkMapper]:
    """A scene and the experts' IK mapper per suite, built once per process."""
    scene = make_scene(suite)
    return scene, ChunkIK(scene.robot, IKConfig.for_robot(scene.robot.spec), table=scene.table).mapper("task")


#: Simulated time an expert gets per instruction, s.
EXPERT_SECONDS = {"panda": 25.0, "aloha": 45.0}


def expert_episode(
    seed: int,
    suite: str = "panda",
    kind: str | None = None,
    delay: int = 4,
    horizon: int = 8,
    record: bool = False,
    instruction_seed: int | None = None,
) -> EpisodeResult:
    """One scripted-expert episode: reset the suite's scene with `seed`, draw an instruction (of
    type `kind`, or any type as `sample_task` does), run it with delay k = `delay`.

    instruction_seed: None draws the instruction from the scene's own generator; an integer
        draws it (and the episode's randomness) from one seeded by (seed, instruction_seed), so
        one scene can be demonstrated under several instructions."""
    scene, mapper = _workbench(suite)
    rng = np.random.default_rng(seed)
    scene.reset(rng)
    if instruction_seed is not None:
        rng = np.random.default_rng([seed, instruction_seed])
    task = sample_task(scene, rng) if kind is None else sample_task_of_kind(scene, rng, kind)
    return run_episode(
        scene, task, expert_factory(), mapper, FixedDelay(delay), horizon, EXPERT_SECONDS[suite], rng,
        record=record, seed=seed,
    )


def make_expert_episode(
    seed: int,
    suite: str = "panda",
    kind: str | None = None,
    delay: int = 4,
    horizon: int = 8,
    instruction_seed: int | None = None,
) -> Episode:
    """A recorded scripted-expert demonstration (for `bicpo_wbc.data.generate_episodes`)."""
    return expert_episode(seed, suite, kind, delay, horizon, record=True, instruction_seed=instruction_seed).episodes[0]


def make_scene_instruction_episode(seeds: tuple[int, int], suite: str = "panda") -> Episode:
    """A recorded demonstration of scene `seeds[0]` under its instruction variant `seeds[1]`
    (0: the scene's own instruction, as `make_expert_episode`; others: `instruction_seed`)."""
    scene_seed, variant = seeds
    return make_expert_episode(scene_seed, suite, instruction_seed=variant or None)


@dataclass(frozen=True)
class DemonstrationJob:
    """One demonstration to record (`record_demonstration`): scene `scene_seed` of `suite` under
    its instruction variant `variant`; picklable, and keyed by `bicpo_wbc.episode_store`."""

    scene_seed: int
    variant: int
    suite: str

    def stored_as(self, digest) -> dict:
        """The demonstration as the store keys it (no bundle drives it)."""
        return {"demonstration": {"scene_seed": self.scene_seed, "variant": self.variant, "suite": self.suite}}


def record_demonstration(job: DemonstrationJob) -> Episode:
    """`make_scene_instruction_episode` of the job (for `bicpo_wbc.data.generate_episodes`)."""
    return make_scene_instruction_episode((job.scene_seed, job.variant), job.suite)
