"""Argument types shared by the package's command lines: each parses one value or raises
argparse.ArgumentTypeError, so that a bad value ends in argparse's one usage line and exit
status 2 before anything heavy is imported or run."""

from __future__ import annotations

import argparse


def positive_int(text: str) -> int:
    """An integer >= 1 (episodes, steps, chunks, workers)."""
    return _bounded(text, int, minimum=1, what="an integer >= 1")


def non_negative_int(text: str) -> int:
    """An integer >= 0 (seeds, counts that may be zero)."""
    return _bounded(text, int, minimum=0, what="an integer >= 0")


def positive_float(text: str) -> float:
    """A finite number > 0 (learning rates, scales)."""
    value = _bounded(text, float, minimum=0.0, what="a finite number > 0")
    if value == 0.0:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a finite number > 0")
    return value


def fraction(text: str) -> float:
    """A number in [0, 1] (dropout probabilities)."""
    value = _bounded(text, float, minimum=0.0, what="a number in [0, 1]")
    if value > 1.0:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a number in [0, 1]")
    return value


def segments(text: str) -> tuple[tuple[int, float], ...]:
    """Training segments "STEPS@LR,STEPS@LR,..." (steps >= 1, a finite peak learning rate > 0),
    or "none" for no segment."""
    if text.strip().lower() == "none":
        return ()
    parsed = []
    for part in text.split(","):
        steps, at, lr = part.strip().partition("@")
        if not at:
            raise argparse.ArgumentTypeError(f"{part!r}: expected STEPS@LR, e.g. 8000@3e-4")
        parsed.append((positive_int(steps), positive_float(lr)))
    return tuple(parsed)


def _bounded(text: str, kind: type, *, minimum: float, what: str):
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected {what}") from None
    if not (value >= minimum and value != float("inf")):  # NaN fails the comparison
        raise argparse.ArgumentTypeError(f"{text!r}: expected {what}")
    return value
