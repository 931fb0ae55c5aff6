"""How a new chunk's joint targets join the commands still queued from the outgoing chunk.

The execution baselines that deployments use without continuation-aware generation:

- `Replace`: the new chunk takes over at the handoff (naive asynchronous execution, and what
  BICPO-VLA, RTC and Legato use: their chunks are built to continue the outgoing one).
- `Blend`: over the overlap, a fixed convex weight of old and new (e.g. 0.3 old, 0.7 new), the
  common asynchronous-runtime default; new only after the overlap.
- `TemporalEnsemble`: ACT-style temporal ensembling: every cycle's command is the weighted mean
  of all predictions made for that cycle, weight exp(-m i) for the i-th oldest prediction.

Each merge takes the queued commands (m, n) with the number of predictions averaged into each
(m,) and the new targets (h, n), and returns the new queue and counts. Convex combinations of targets inside
the box position limits stay inside them; the servo checks every command again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np


class Merge(Protocol):
    name: str

    def __call__(self, queued: np.ndarray, counts: np.ndarray, new: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(queue (h, n), counts (h,)) after the handoff."""


@dataclass(frozen=True)
class Replace:
    """The new chunk replaces what is queued."""

    name: str = "replace"

    def __call__(self, queued, counts, new):
        return new, np.ones(new.shape[0], dtype=np.int64)


@dataclass(frozen=True)
class Blend:
    """old_weight * old + (1 - old_weight) * new over the overlap, then new."""

    old_weight: float = 0.3
    name: str = "blend"

    def __post_init__(self):
        if not 0.0 <= self.old_weight <= 1.0:
            raise ValueError(f"blend old_weight {self.old_weight} must be in [0, 1]")

    def __call__(self, queued, counts, new):
        merged = new.copy()
        overlap = min(queued.shape[0], new.shape[0])
        merged[:overlap] = self.old_weight * queued[:overlap] + (1.0 - self.old_weight) * new[:overlap]
        return merged, np.ones(new.shape[0], dtype=np.int64)


@dataclass(frozen=True)
class TemporalEnsemble:
    """ACT's temporal ensembling with decay m: the i-th oldest prediction for a cycle weighs
    exp(-m i) (i = 0 the oldest), so older predictions weigh more."""

    decay: float = 0.01
    name: str = "ensemble"

    def __post_init__(self):
        if not (math.isfinite(self.decay) and self.decay >= 0):
            raise ValueError(f"ensemble decay {self.decay} must be finite and >= 0")

    def _accumulated(self, counts: np.ndarray) -> np.ndarray:
        """sum_{i < c} exp(-m i): the total weight of c predictions."""
        if self.decay == 0.0:
            return counts.astype(np.float64)
        ratio = math.exp(-self.decay)
        return (1.0 - ratio**counts) / (1.0 - ratio)

    def __call__(self, queued, counts, new):
        overlap = min(queued.shape[0], new.shape[0])
        merged = new.copy()
        out_counts = np.ones(new.shape[0], dtype=np.int64)
        if overlap:
            c = counts[:overlap]
            old_weight = self._accumulated(c)
            new_weight = np.exp(-self.decay * c)
            total = old_weight + new_weight
            merged[:overlap] = (old_weight[:, None] * queued[:overlap] + new_weight[:, None] * new[:overlap]) / total[
                :, None
            ]
            out_counts[:overlap] = c + 1
        return merged, out_counts


MERGES = {"replace": Replace, "blend": Blend, "ensemble": TemporalEnsemble}
