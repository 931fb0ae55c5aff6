"""The objects an instruction names: phrases, token matching, ambiguity and padding."""

from __future__ import annotations

import numpy as np
import pytest

from bicpo_wbc.sim import make_scene
from bicpo_wbc.sim.objects import CATEGORIES, COLORS
from bicpo_wbc.sim.observations import TOKEN_DIM, TOKEN_LAYOUT, object_tokens
from bicpo_wbc.sim.tasks import all_tasks
from bicpo_wbc.train.referents import ReferentError, named_objects, named_phrases


def tokens_of(*objects: tuple[str, str], padding: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Tokens (N + padding, TOKEN_DIM) of (color, category) objects at random positions."""
    rng = np.random.default_rng(0)
    tokens = np.zeros((len(objects) + padding, TOKEN_DIM))
    for row, (color, category) in zip(tokens, objects):
        row[TOKEN_LAYOUT["position"]] = rng.uniform(-0.3, 0.3, 3)
        row[TOKEN_LAYOUT["color"].start + list(COLORS).index(color)] = 1.0
        row[TOKEN_LAYOUT["category"].start + CATEGORIES.index(category)] = 1.0
    return tokens, np.arange(len(tokens)) < len(objects)


def test_phrases_come_in_order_of_mention_with_or_without_a_color():
    assert named_phrases("place the red block on the blue pad") == [("red", "block"), ("blue", "pad")]
    assert named_phrases("insert the peg into the socket") == [(None, "peg"), (None, "socket")]
    assert named_phrases("hand the red cube from the left arm to the right arm") == [("red", "block")]
    assert named_phrases("push the blue block to the left") == [("blue", "block")]


def test_each_phrase_names_the_one_matching_row():
    tokens, mask = tokens_of(("blue", "block"), ("red", "block"), ("blue", "pad"), ("red", "pad"))
    assert named_objects("place the red block on the blue pad", tokens, mask).tolist() == [1, 2]
    assert named_objects("stack the blue block on the red block", tokens, mask).tolist() == [0, 1]
    assert named_objects("push the red block to the left", tokens, mask).tolist() == [1, -1]
    assert named_objects("pick up the green block", tokens, mask).tolist() == [-1, -1]  # not in the scene


def test_ambiguous_phrases_and_padding_name_nothing():
    tokens, mask = tokens_of(("red", "block"), ("red", "block"), ("gray", "peg"))
    assert named_objects("pick up the red block", tokens, mask).tolist() == [-1, -1]
    assert named_objects("insert the peg into the socket", tokens, mask).tolist() == [2, -1]
    tokens[3] = tokens[2]  # a padded row that looks like a peg is not an object
    assert named_objects("insert the peg into the socket", tokens, mask).tolist() == [2, -1]


@pytest.mark.parametrize("robot", ["panda", "aloha"])
def test_every_suite_instruction_names_its_task_objects(robot):
    scene = make_scene(robot)
    tokens, mask = object_tokens(scene)
    for task in all_tasks(scene):
        referents = named_objects(task.instruction, tokens, mask)
        assert scene.object_names[referents[0]] == task.target, task.instruction
        if task.destination in scene.object_names:
            assert scene.object_names[referents[1]] == task.destination, task.instruction
        else:
            assert referents[1] == -1, task.instruction


def test_tokens_of_another_layout_are_refused():
    with pytest.raises(ReferentError, match="expected"):
        named_objects("pick up the red block", np.zeros((4, 7)), np.ones(4, dtype=bool))
