"""The objects an instruction names, as rows of the scene's object tokens.

An instruction names its objects as "the <color> <noun>" ("place the red block on the blue pad")
or "the <noun>" ("insert the peg into the socket"). Each such phrase, in order of mention, picks
the token rows whose category one-hot (and color one-hot, when a color is said) matches; a phrase
that matches exactly one row names it. These are the training labels of BICPO-VLA's grounding
loss (`BicpoConfig.lambda_ground`): which routed token each of the visual selector's queries
should attend to.

Shapes: tokens (N, TOKEN_DIM) in `bicpo_wbc.sim.observations.TOKEN_LAYOUT`, mask (N,) bool,
referents (slots,) int64 with -1 where a slot names nothing (fewer phrases, or none that matches
exactly one object).
"""

from __future__ import annotations

import numpy as np

from bicpo_wbc.errors import BicpoError
from bicpo_wbc.sim.objects import CATEGORIES, COLORS
from bicpo_wbc.sim.observations import TOKEN_DIM, TOKEN_LAYOUT
from policies.encoders import WordTokenizer

#: Nouns of the suites' instructions and the object category each names.
NOUN_CATEGORY: dict[str, str] = {
    "block": "block",
    "cube": "block",
    "pad": "pad",
    "peg": "peg",
    "socket": "socket",
    "cylinder": "cylinder",
}
#: Referent slots per instruction: the manipulated object and its destination.
REFERENT_SLOTS = 2

_COLOR_ORDER = tuple(COLORS)


class ReferentError(BicpoError, ValueError):
    """Object tokens that do not have the simulator's token layout."""


def named_phrases(instruction: str) -> list[tuple[str | None, str]]:
    """(color or None, category) of each object phrase of the instruction, in order."""
    words = WordTokenizer.split(instruction)
    phrases = []
    for i, word in enumerate(words):
        if word in NOUN_CATEGORY:
            color = words[i - 1] if i > 0 and words[i - 1] in COLORS else None
            phrases.append((color, NOUN_CATEGORY[word]))
    return phrases


def named_objects(instruction: str, tokens: np.ndarray, mask: np.ndarray, slots: int = REFERENT_SLOTS) -> np.ndarray:
    """Rows (slots,) int64 of the objects the instruction names, in order; -1 where none.

    Raises:
        ReferentError: tokens is not (N, TOKEN_DIM) or mask not (N,).
    """
    tokens, mask = np.asarray(tokens), np.asarray(mask, dtype=bool)
    if tokens.ndim != 2 or tokens.shape[1] != TOKEN_DIM or mask.shape != tokens.shape[:1]:
        raise ReferentError(f"tokens {tokens.shape} and mask {mask.shape}: expected (N, {TOKEN_DIM}) and (N,)")
    color_of = np.argmax(tokens[:, TOKEN_LAYOUT["color"]], axis=1)
    category_of = np.argmax(tokens[:, TOKEN_LAYOUT["category"]], axis=1)
    referents = np.full(slots, -1, dtype=np.int64)
    for slot, (color, category) in enumerate(named_phrases(instruction)[:slots]):
        match = mask & (category_of == CATEGORIES.index(category))
        if color is not None:
            match &= color_of == _COLOR_ORDER.index(color)
        if match.sum() == 1:
            referents[slot] = int(np.flatnonzero(match)[0])
    return referents
