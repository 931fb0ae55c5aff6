"""A deployable policy bundle: weights and config, tokenizer, normalizer, layout, robot.

    bundle/
      bundle.json        {"format", "robot", "kind", "layout", "handoff_active", "rtc"}
      tokenizer.json     the instruction tokenizer
      normalizer.json    action / proprio / command statistics
      policy/            policies.trainer checkpoint: model.safetensors + config.json

Nothing is pickled. Loading checks the format, the robot and every file, and names the file and
the mismatch when something is wrong.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

from bicpo_wbc.errors import BicpoError
from bicpo_wbc.runtime.features import Normalizer, PairLayout
from policies.base import ChunkPolicy
from policies.bicpo_vla import BicpoVLA
from policies.encoders import WordTokenizer
from policies.flow_matching import FlowMatchingPolicy
from policies.legato import LegatoPolicy
from policies.rtc import RTCConfig, RTCSampler
from policies.trainer import CheckpointError, load_checkpoint, save_checkpoint

BUNDLE_FORMAT = "bicpo-wbc-bundle/1"
#: Policy kinds and the class whose checkpoint a bundle holds (RTC wraps a flow-matching host).
POLICY_CLASSES: dict[str, type[ChunkPolicy]] = {
    "bicpo": BicpoVLA,
    "flow-matching": FlowMatchingPolicy,
    "rtc": FlowMatchingPolicy,
    "legato": LegatoPolicy,
}


class BundleError(BicpoError, ValueError):
    """A bundle that is missing, corrupt, or built for something else; names the file."""


@dataclass(frozen=True)
class Bundle:
    """A loaded bundle.

    Attributes:
        robot: the robot it was trained for.
        kind: "bicpo", "flow-matching", "rtc" or "legato".
        policy: the policy (for "rtc", the RTCSampler around the host).
        tokenizer, normalizer, layout: as in training.
        handoff_active: False for a BICPO-VLA trained without its continuation stage: the source
            then feeds zero handoff features, as in its training.
    """

    robot: str
    kind: str
    policy: ChunkPolicy
    tokenizer: WordTokenizer
    normalizer: Normalizer
    layout: PairLayout
    handoff_active: bool


def save_bundle(
    path: str | Path,
    *,
    robot: str,
    kind: str,
    policy: ChunkPolicy,
    tokenizer: WordTokenizer,
    normalizer: Normalizer,
    layout: PairLayout,
    handoff_active: bool = True,
    rtc: RTCConfig | None = None,
) -> Path:
    """Write a bundle directory; for kind "rtc", `policy` is the host and `rtc` its config."""
    if kind not in POLICY_CLASSES:
        raise BundleError(f"unknown policy kind {kind!r}; known: {sorted(POLICY_CLASSES)}")
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    save_checkpoint(policy, path / "policy")
    (path / "tokenizer.json").write_text(tokenizer.to_json())
    (path / "normalizer.json").write_text(normalizer.to_json())
    meta = {
        "format": BUNDLE_FORMAT,
        "robot": robot,
        "kind": kind,
        "layout": asdict(layout),
        "handoff_active": handoff_active,
        "rtc": asdict(rtc) if rtc is not None else None,
    }
    (path / "bundle.json").write_text(json.dumps(meta, indent=2) + "\n")
    return path


def save_derived(path: str | Path, bundle: Bundle, policy: ChunkPolicy) -> Path:
    """Write `policy`, a fine-tuned copy of `bundle`'s policy (DPO, SFT), as a bundle with
    everything else of `bundle`: robot, kind, tokenizer, normalizer, layout, handoff flag, and
    for kind "rtc" the RTCSampler's config (its host is what is saved)."""
    if bundle.kind == "rtc":
        if not isinstance(policy, RTCSampler):
            raise BundleError(f"an 'rtc' bundle saves an RTCSampler, got a {type(policy).__name__}")
        policy, rtc = policy.host, policy.config
    else:
        rtc = None
    return save_bundle(path, robot=bundle.robot, kind=bundle.kind, policy=policy, tokenizer=bundle.tokenizer,
                       normalizer=bundle.normalizer, layout=bundle.layout, handoff_active=bundle.handoff_active,
                       rtc=rtc)  # fmt: skip


def _read(path: Path) -> str:
    try:
        return path.read_text()
    except FileNotFoundError as exc:
        raise BundleError(f"{path}: missing") from exc


def load_bundle(path: str | Path, *, robot: str, kind: str | None = None) -> Bundle:
    """Load a bundle for `robot` (and `kind`, if given), or raise BundleError naming the file."""
    path = Path(path)
    meta_path = path / "bundle.json"
    try:
        meta = json.loads(_read(meta_path))
    except json.JSONDecodeError as exc:
        raise BundleError(f"{meta_path}: corrupt ({exc})") from exc
    if meta.get("format") != BUNDLE_FORMAT:
        raise BundleError(f"{meta_path}: format {meta.get('format')!r}, expected {BUNDLE_FORMAT!r}")
    if meta.get("robot") != robot:
        raise BundleError(f"{meta_path}: built for robot {meta.get('robot')!r}, not {robot!r}")
    if kind is not None and meta.get("kind") != kind:
        raise BundleError(f"{meta_path}: holds a {meta.get('kind')!r} policy, not {kind!r}")
    try:
        layout = PairLayout(**{k: tuple(v) if isinstance(v, list) else v for k, v in meta["layout"].items()})
        tokenizer = WordTokenizer.from_json(_read(path / "tokenizer.json"))
        normalizer = Normalizer.from_json(_read(path / "normalizer.json"))
        policy = load_checkpoint(path / "policy", POLICY_CLASSES[meta["kind"]])
    except CheckpointError as exc:
        raise BundleError(str(exc)) from exc
    except (KeyError, TypeError, ValueError) as exc:
        raise BundleError(f"{path}: corrupt bundle ({type(exc).__name__}: {exc})") from exc
    if meta["kind"] == "rtc":
        policy = RTCSampler(policy, RTCConfig(**meta["rtc"]))
    return Bundle(
        robot=robot,
        kind=meta["kind"],
        policy=policy,
        tokenizer=tokenizer,
        normalizer=normalizer,
        layout=layout,
        handoff_active=bool(meta["handoff_active"]),
    )
