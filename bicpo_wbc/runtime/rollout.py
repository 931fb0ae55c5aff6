"""Frozen action-state rollout: (servo state at request, known outgoing commands) -> handoff state.

While the next chunk is inferred for k control cycles, the servo keeps executing the known outgoing
commands U = (u_r, ..., u_{r+k-1}) (eq:old_commands). The rollout applies the servo's own Ruckig
time parameterization to them, cycle by cycle (eq:roll_step), so it predicts the setpoint state at
the handoff exactly; the difference to the request state is the displacement during inference
(eq:roll_delta). Pinocchio gives the end-effector poses and velocities there. The rollout never
simulates physics and never touches the robot.

State vector h = [q; v; a], shape (3n,), n command channels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bicpo_wbc.errors import BicpoError
from controllers.errors import real_array
from controllers.timing import POSITION_SLACK, JointTiming, ServoState
from robots.model import Robot


class RolloutError(BicpoError, ValueError):
    """Bad input to the rollout: shapes, non-numeric or non-finite values, k < 1, commands outside
    the limits, a request state outside its limits (its last command included)."""


@dataclass(frozen=True)
class HandoffState:
    """The rolled state at the handoff cycle r + k.

    Attributes:
        k: the delay in control cycles.
        request: h_r, the servo state at the request cycle.
        handoff: h_{r+k}, the servo state at the handoff (its `command` is u_{r+k-1}).
        before_last: (n,) u_{r+k-2}, the command before it (for k = 1 the request's own last
            command u_{r-1}): the stream reached u_{r+k-1} with the step u_{r+k-1} - u_{r+k-2}.
        delta: (3n,) dh = h_{r+k} - h_r (eq:roll_delta).
        ee_poses: (n_ee, 4, 4) end-effector world poses at the handoff (m).
        ee_velocities: (n_ee, 6) end-effector velocities at the handoff, linear (m/s) then
            angular (rad/s), world-aligned.
    """

    k: int
    request: ServoState
    handoff: ServoState
    before_last: np.ndarray
    delta: np.ndarray
    ee_poses: np.ndarray
    ee_velocities: np.ndarray

    @property
    def features(self) -> np.ndarray:
        """[h_{r+k}; dh], shape (6n,): the input of the policy's handoff projector (eq:handoff)."""
        return np.concatenate([self.handoff.vector(), self.delta])


@dataclass(frozen=True)
class HandoffBatch:
    """Rolled handoff states of B requests; the fields of HandoffState stacked on axis 0.

    Attributes:
        k: the delay shared by the batch.
        handoff: (B, 3n) h_{r+k}.
        delta: (B, 3n) dh.
        last_command: (B, n) u_{r+k-1}.
        ee_poses: (B, n_ee, 4, 4).
        ee_velocities: (B, n_ee, 6).
    """

    k: int
    handoff: np.ndarray
    delta: np.ndarray
    last_command: np.ndarray
    ee_poses: np.ndarray
    ee_velocities: np.ndarray

    @property
    def features(self) -> np.ndarray:
        """(B, 6n) [h_{r+k}; dh] per request."""
        return np.concatenate([self.handoff, self.delta], axis=1)


class HandoffRollout:
    """Rolls the servo's setpoint state through known outgoing commands.

    Args:
        robot: the robot whose servo executes the commands.
    """

    def __init__(self, robot: Robot):
        self.robot = robot
        self.timing = JointTiming(robot.spec)
        self.n = robot.spec.n
        # Commands within the timing's slack pass here as they would at the servo.
        self._q_min = robot.spec.position_min - POSITION_SLACK
        self._q_max = robot.spec.position_max + POSITION_SLACK
        self._request_bounds: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # see _request_passes

    def _check_commands(self, commands: np.ndarray) -> np.ndarray:
        commands = real_array(commands, "outgoing commands", RolloutError)
        if commands.ndim != 2 or commands.shape[1] != self.n:
            raise RolloutError(f"outgoing commands have shape {commands.shape}, expected (k, {self.n})")
        if commands.shape[0] < 1:
            raise RolloutError("k = 0: the rollout needs at least one outgoing command")
        inside = (commands >= self._q_min) & (commands <= self._q_max)
        if inside.all():  # NaN is never inside: finite too
            return commands
        finite = np.isfinite(commands)
        if not finite.all():
            raise RolloutError(f"outgoing commands {np.flatnonzero(~finite.all(axis=1)).tolist()} contain non-finite values")
        j = int(np.flatnonzero(~inside.all(axis=1))[0])
        try:
            self.timing.check_target(commands[j], name=f"outgoing command {j}")
        except ValueError as exc:
            raise RolloutError(str(exc)) from exc
        return commands

    def _request_passes(self, state: ServoState, commands: np.ndarray) -> bool:
        """Whether the request state and the commands (k, n) pass `_check_state` and
        `_check_commands` unchanged: float64 arrays of their shapes, within the limits. Both
        stacked into one array, checked by one comparison (NaN fails it); False sends them
        through those checks, which name what is wrong."""
        if type(commands) is not np.ndarray or commands.dtype != np.float64 or commands.ndim != 2:
            return False
        k, n = commands.shape
        try:
            stacked = np.concatenate((np.array([state.q, state.v, state.a, state.command], dtype=np.float64), commands))
        except (TypeError, ValueError):  # ragged or non-numeric fields, or commands of another width
            return False
        bounds = self._request_bounds.get(k)
        if bounds is None:
            rows = np.ones((k, 1))
            low, high = self.timing.state_bounds
            bounds = self._request_bounds[k] = (
                np.concatenate((low, rows * self._q_min)),
                np.concatenate((high, rows * self._q_max)),
            )
        return k >= 1 and n == self.n and bool(((stacked >= bounds[0]) & (stacked <= bounds[1])).all())

    def _check_state(self, state: ServoState) -> None:
        try:
            self.timing.check_state(state)
        except ValueError as exc:
            raise RolloutError(f"request state: {exc}") from exc

    def roll(self, state: ServoState, commands: np.ndarray) -> HandoffState:
        """Roll h_r through U (k, n) to the handoff (eq:roll_step, eq:roll_delta).

        Raises:
            RolloutError: malformed state or commands, k < 1, commands outside the limits, a
                request state whose position or last command u_{r-1} lies outside the limits.
        """
        if not self._request_passes(state, commands):
            self._check_state(state)
            commands = self._check_commands(commands)
        handoff = self.timing.run_checked(state, commands)
        ee_poses, ee_velocities = self.robot.fk_with_velocity(handoff.q, handoff.v)
        return HandoffState(
            k=commands.shape[0],
            request=state,
            handoff=handoff,
            before_last=commands[-2] if commands.shape[0] >= 2 else state.command,
            delta=handoff.vector() - state.vector(),
            ee_poses=ee_poses,
            ee_velocities=ee_velocities,
        )

    def roll_batch(
        self,
        q: np.ndarray,
        v: np.ndarray,
        a: np.ndarray,
        last_command: np.ndarray,
        commands: np.ndarray,
    ) -> HandoffBatch:
        """Roll B requests that share the delay k.

        Args:
            q, v, a: (B, n) request setpoint states.
            last_command: (B, n) u_{r-1} of each request.
            commands: (B, k, n) outgoing commands of each request.
        """
        commands = real_array(commands, "batched commands", RolloutError)
        if commands.ndim != 3 or commands.shape[2] != self.n:
            raise RolloutError(f"batched commands have shape {commands.shape}, expected (B, k, {self.n})")
        batch = commands.shape[0]
        arrays = [real_array(x, name, RolloutError) for name, x in zip(("q", "v", "a", "last_command"), (q, v, a, last_command))]
        for name, x in zip(("q", "v", "a", "last_command"), arrays):
            if x.shape != (batch, self.n):
                raise RolloutError(f"{name} has shape {x.shape}, expected ({batch}, {self.n})")
        rolled = [
            self.roll(ServoState(q=arrays[0][b], v=arrays[1][b], a=arrays[2][b], command=arrays[3][b]), commands[b])
            for b in range(batch)
        ]
        n_ee = len(self.robot.spec.end_effectors)
        return HandoffBatch(
            k=commands.shape[1],
            handoff=np.array([h.handoff.vector() for h in rolled]).reshape(batch, 3 * self.n),
            delta=np.array([h.delta for h in rolled]).reshape(batch, 3 * self.n),
            last_command=np.array([h.handoff.command for h in rolled]).reshape(batch, self.n),
            ee_poses=np.array([h.ee_poses for h in rolled]).reshape(batch, n_ee, 4, 4),
            ee_velocities=np.array([h.ee_velocities for h in rolled]).reshape(batch, n_ee, 6),
        )
