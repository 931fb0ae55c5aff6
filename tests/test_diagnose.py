"""The closed-loop diagnosis: recolored instructions, and the three measurements on a tiny policy."""

import numpy as np
import pytest
import torch

import robots
from bicpo_wbc.diagnose import diagnose, recolored, report
from bicpo_wbc.runtime.bundle import Bundle
from bicpo_wbc.runtime.features import Normalizer, PairLayout
from bicpo_wbc.train.imitation import ModelSize, make_policy, suite_tokenizer
from controllers.task_space import task_space_chunk

pytestmark = pytest.mark.usefixtures("one_thread")


def test_recolored_replaces_the_first_color_word_only():
    assert recolored("stack the green block on the red block") == [
        "stack the red block on the red block",
        "stack the blue block on the red block",
    ]
    assert recolored("open the gripper") == []
    assert recolored("put the reddish block down") == []


@pytest.mark.slow
def test_the_diagnosis_measures_every_request_and_episode():
    robot, tokenizer = robots.load_robot("panda"), suite_tokenizer("panda")
    torch.manual_seed(0)
    layout = PairLayout(proprio="position")
    n, home = robot.spec.n, task_space_chunk(robot, robot.spec.home[None])[0]
    normalizer = Normalizer(home, np.r_[[0.05] * 3, [0.1] * 6, [0.01]], np.zeros(2 * n), np.ones(2 * n),
                            robot.spec.home, np.ones(n))  # fmt: skip
    policy = make_policy("bicpo", robot, layout, tokenizer, ModelSize(32, 2, 1))
    bundle = Bundle("panda", "bicpo", policy, tokenizer, normalizer, layout, handoff_active=True)
    result = diagnose(bundle, "panda", episodes=1)
    assert result.shadow_error.size >= 5 and np.all(result.shadow_error > 0)
    assert result.instruction_shift.size == result.shadow_error.size and np.all(result.instruction_shift >= 0)
    assert result.closed_loop_success.tolist() == [False]  # an untrained policy near home
    assert 0 < result.closest_approach[0] < 1.0
    assert "closed loop: 0/1 succeeded" in report(result)
    with pytest.raises(ValueError, match="task-space"):
        diagnose(Bundle("panda", "bicpo", policy, tokenizer, normalizer, PairLayout(action_space="joint"), True),
                 "panda", episodes=1)  # fmt: skip
