"""A real recorded episode for tests that need demonstrations without running an expert."""

import numpy as np

from bicpo_wbc.data import Episode
from bicpo_wbc.sim.observations import observe
from controllers.task_space import task_space_chunk


def moving_episode(scene, seed, cycles=40):
    """A real recorded episode: a smooth joint motion executed by the servo in the scene."""
    scene.reset(np.random.default_rng(seed))
    spec, servo = scene.robot.spec, scene.servo
    rows = {k: [] for k in ("state", "objects", "q", "v", "a", "command", "action")}
    for t in range(cycles):
        obs = observe(scene)
        rows["state"].append(np.r_[obs.q, obs.v])
        rows["objects"].append(obs.objects.reshape(-1))
        for name, value in zip(("q", "v", "a", "command"), (servo.state.q, servo.state.v, servo.state.a, servo.state.command)):
            rows[name].append(value)
        u = spec.home.copy()
        u[:7] += 0.15 * np.sin(0.3 * t + seed)
        u[7] = 0.03
        servo.execute(u)
        rows["action"].append(u)
    action = np.array(rows["action"])
    return Episode(
        instruction="pick up the red block",
        state=np.array(rows["state"], dtype=np.float32),
        objects=np.array(rows["objects"], dtype=np.float32),
        action=action,
        task_action=task_space_chunk(scene.robot, action),
        servo_q=np.array(rows["q"]),
        servo_v=np.array(rows["v"]),
        servo_a=np.array(rows["a"]),
        servo_command=np.array(rows["command"]),
        success=True,
        seed=seed,
    )
