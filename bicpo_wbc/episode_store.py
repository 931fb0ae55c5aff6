"""Finished episodes kept on disk, so that an interrupted table or round of corrections resumes
where it stopped and a row two tables share (the same bundle, merge, delay and episode) runs once.

An episode's result is a function of its job alone (`bicpo_wbc.evaluate._EpisodeJob`: the
method, delay, chain length, robot, seed set, index and simulated seconds;
`bicpo_wbc.corrections.CorrectionJob`: the driving bundle, scene seed, takeover and suite), of
the bundles' files and of the code that runs it. The store's key hashes all three: the job with
its bundles replaced by `bundle_digest`, and `source_digest` over the project's code and robot
models, so an edit of either runs the episode again instead of reusing a stale result. Entries
are pickled results, one file per episode, written atomically; load a store only from a folder
you wrote yourself (unpickling runs code).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import pickle
import tempfile
from pathlib import Path
from typing import Any, Callable, Protocol

from bicpo_wbc.runtime.bundle import bundle_digest

#: The top-level packages whose files decide what an episode does (their bundles excluded).
SOURCE_PACKAGES = ("bicpo_wbc", "controllers", "policies", "robots")
_SKIPPED_FOLDERS = {"__pycache__", "checkpoints"}


@functools.cache
def source_digest() -> str:
    """SHA-256 over the files of SOURCE_PACKAGES as imported (relative names and contents),
    bundles and byte-code left out: equal digests run the same code on the same robot models."""
    import importlib

    digest = hashlib.sha256()
    for name in SOURCE_PACKAGES:
        root = Path(importlib.import_module(name).__file__).resolve().parent
        files = sorted(f for f in root.rglob("*") if f.is_file() and not _SKIPPED_FOLDERS & set(f.relative_to(root).parts))
        for file in files:
            digest.update(f"{name}/{file.relative_to(root).as_posix()}".encode() + b"\0" + file.read_bytes())
    return digest.hexdigest()


class StoredJob(Protocol):
    """A job whose result the store keeps: an evaluation episode (`bicpo_wbc.evaluate`) or a
    correction episode (`bicpo_wbc.corrections.CorrectionJob`)."""

    def stored_as(self, digest: Callable[[str | Path], str]) -> dict:
        """What the job runs, JSON-able, each bundle named by `digest(path)` (its content)."""
        ...


class EpisodeStore:
    """A folder of finished episodes, one file per episode job (see the module docstring).

    Args:
        folder: where the entries live (created when missing).
    """

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)

    def key(self, job: StoredJob) -> str:
        """The job's entry name: SHA-256 of what the job runs (`job.stored_as`, its bundles as
        `bundle_digest`) and `source_digest`."""
        described = {**job.stored_as(lambda bundle: _bundle_digest(Path(bundle).resolve())), "source": source_digest()}
        return hashlib.sha256(json.dumps(described, sort_keys=True, default=repr).encode()).hexdigest()

    def has(self, job: StoredJob) -> bool:
        """Whether `job` has run (its result may be None: an episode that kept nothing)."""
        return (self.folder / f"{self.key(job)}.pkl").is_file()

    def load(self, job: StoredJob) -> Any:
        """The stored result of `job`, or None when it has not run (`has` tells the two Nones
        apart)."""
        path = self.folder / f"{self.key(job)}.pkl"
        if not path.is_file():
            return None
        with path.open("rb") as file:
            return pickle.load(file)

    def save(self, job: StoredJob, result: Any) -> None:
        """Keep `result` as the entry of `job` (written to a temporary file, then renamed, so an
        interrupted write leaves no entry)."""
        handle, temporary = tempfile.mkstemp(dir=self.folder, suffix=".tmp")
        with os.fdopen(handle, "wb") as file:
            pickle.dump(result, file, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(temporary, self.folder / f"{self.key(job)}.pkl")


@functools.lru_cache(maxsize=64)
def _bundle_digest(path: Path) -> str:
    return bundle_digest(path)
