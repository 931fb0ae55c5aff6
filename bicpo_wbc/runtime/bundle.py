"""A deployable policy bundle: weights and config, tokenizer, normalizer, layout, robot, and how
it was made.

    bundle/
      bundle.json        {"format", "robot", "kind", "layout", "handoff_active", "recipe",
                          "commit"}
      tokenizer.json     the instruction tokenizer
      normalizer.json    action / proprio / command statistics
      policy/            policies.trainer checkpoint: model.safetensors + config.json
      preference.json    the report of the preference stage that made it (DPO, SFT bundles)

An RTC bundle holds no weights: its bundle.json names its host, a flow-matching bundle, by a
path relative to the bundle folder, and the RTC config; tokenizer, normalizer and layout are the
host's. Shipped RTC bundles refer to "../flow-matching"; an RTC bundle whose host weights were
fine-tuned (DPO, SFT) keeps them in its own "host/" folder.

    rtc/
      bundle.json        {"format", "robot", "kind": "rtc", "host", "rtc", "recipe", "commit"}
      preference.json    (optional, as above)

`recipe` is what the caller says trained the bundle (a JSON mapping: configuration, data folder
and episode count, steps, learning rate); `commit` is the git commit of the code that wrote it
(`<40 hex digits>`, with "-dirty" appended when tracked files differed from it), or null when
the package was not in a git checkout. Bundles written without them load with None.

Nothing is pickled. Loading checks the format, the robot and every file, and names the file and
the mismatch when something is wrong.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from bicpo_wbc.errors import BicpoError
from bicpo_wbc.runtime.features import Normalizer, PairLayout
from policies.base import ChunkPolicy
from policies.bicpo_vla import BicpoVLA
from policies.encoders import WordTokenizer
from policies.flow_matching import FlowMatchingPolicy
from policies.legato import LegatoPolicy
from policies.rtc import RTCConfig, RTCError, RTCSampler
from policies.training_rtc import TrainingRTCPolicy
from policies.trainer import CheckpointError, load_checkpoint, save_checkpoint

BUNDLE_FORMAT = "bicpo-wbc-bundle/1"
#: Policy kinds that hold weights, and the class of their checkpoint.
POLICY_CLASSES: dict[str, type[ChunkPolicy]] = {
    "bicpo": BicpoVLA,
    "flow-matching": FlowMatchingPolicy,
    "legato": LegatoPolicy,
    "training-rtc": TrainingRTCPolicy,
}
#: Every kind a bundle may be: the weight kinds and "rtc", RTC guidance on a flow-matching host.
KINDS = (*POLICY_CLASSES, "rtc")
#: The preference stage's report inside the bundle it made.
PREFERENCE_REPORT = "preference.json"
#: Where `save_derived` puts the fine-tuned host of an RTC bundle, inside the bundle folder.
DERIVED_HOST = "host"


class BundleError(BicpoError, ValueError):
    """A bundle that is missing, corrupt, or built for something else; names the file."""


@dataclass(frozen=True)
class Bundle:
    """A loaded bundle.

    Attributes:
        robot: the robot it was trained for.
        kind: "bicpo", "flow-matching", "rtc", "legato" or "training-rtc".
        policy: the policy (for "rtc", the RTCSampler around the host).
        tokenizer, normalizer, layout: as in training (for "rtc", the host's).
        handoff_active: False for a BICPO-VLA trained without its continuation stage: the source
            then feeds zero handoff features, as in its training.
        recipe: what trained it, as its writer recorded it (None: not recorded).
        commit: the git commit of the code that wrote it, "-dirty" appended when tracked files
            differed (None: not recorded, or not written from a git checkout).
        preference_report: the report of the preference stage that made it (None: none).
        host: for "rtc", the folder of the flow-matching bundle whose weights it runs; else None.
    """

    robot: str
    kind: str
    policy: ChunkPolicy
    tokenizer: WordTokenizer
    normalizer: Normalizer
    layout: PairLayout
    handoff_active: bool
    recipe: dict[str, Any] | None = None
    commit: str | None = None
    preference_report: dict[str, Any] | None = None
    host: Path | None = None


def bundle_digest(path: Path) -> str:
    """SHA-256 over the files of the bundle at `path` (relative names and contents, its
    preference report left out) and, for an RTC bundle, over its host's as well: two bundles
    with the same digest sample the same chunks (the host found as `load_bundle` finds it,
    from the folder's real location)."""
    path = Path(path)
    digest, folders = hashlib.sha256(), [path]
    host = json.loads((path / "bundle.json").read_text()).get("host")
    if isinstance(host, str):
        folders.append(path.resolve() / host)
    for folder in folders:
        for file in sorted(f for f in folder.rglob("*") if f.is_file() and f.name != "preference.json"):
            digest.update(file.relative_to(folder).as_posix().encode() + b"\0" + file.read_bytes())
    return digest.hexdigest()


def source_commit(folder: str | Path | None = None) -> str | None:
    """The git commit checked out where `folder` (default: this package) lies, "-dirty" appended
    when tracked files differ from it (`git describe --dirty`'s mark; untracked files do not
    count), or None when `folder` holds no tracked file of a git checkout or git is missing."""
    here = Path(__file__).resolve().parent if folder is None else Path(folder)

    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=here, capture_output=True, text=True, check=True, timeout=30).stdout

    try:
        git("ls-files", "--error-unmatch", "--", ".")
        commit = git("rev-parse", "HEAD").strip()
        dirty = bool(git("status", "--porcelain", "--untracked-files=no").strip())
    except (OSError, subprocess.CalledProcessError, subprocess.TimeoutExpired):
        return None
    return f"{commit}-dirty" if dirty else commit


def _json_ready(name: str, value: dict[str, Any] | None) -> dict[str, Any] | None:
    """`value` unchanged if it is None or a mapping JSON can write as it is; else BundleError."""
    if value is None:
        return None
    if not isinstance(value, dict):
        raise BundleError(f"{name}: expected a dict or None, got a {type(value).__name__}")
    try:
        json.dumps(value, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise BundleError(f"{name} is not JSON-ready: {exc}") from exc
    return value


def _write_meta(path: Path, meta: dict[str, Any], recipe: dict[str, Any] | None) -> None:
    meta = {**meta, "recipe": recipe, "commit": source_commit()}
    (path / "bundle.json").write_text(json.dumps(meta, indent=2) + "\n")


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
    recipe: dict[str, Any] | None = None,
) -> Path:
    """Write a bundle directory of a kind that holds weights ("bicpo", "flow-matching",
    "legato", "training-rtc"), with `recipe` (JSON-ready, see the module docstring) and the
    current commit. An RTC bundle refers to its host instead: `save_rtc_bundle`."""
    if kind == "rtc":
        raise BundleError(f"{path}: an 'rtc' bundle holds no weights; save_rtc_bundle writes it with its host's path")
    if kind not in POLICY_CLASSES:
        raise BundleError(f"unknown policy kind {kind!r}; known: {list(KINDS)}")
    recipe = _json_ready("recipe", recipe)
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
    }
    _write_meta(path, meta, recipe)
    return path


def save_rtc_bundle(
    path: str | Path, *, host: str | Path, rtc: RTCConfig, recipe: dict[str, Any] | None = None
) -> Path:
    """Write an RTC bundle at `path`: `rtc` guidance on the flow-matching bundle at `host`, which
    must load; bundle.json records `host` relative to `path` (so the two move together), the
    robot of the host, `recipe` and the current commit. No weights are copied."""
    path, host = Path(path), Path(host)
    robot = _read_meta(host / "bundle.json").get("robot")
    if not isinstance(robot, str):
        raise BundleError(f"{host / 'bundle.json'}: no robot named")
    host_bundle = load_bundle(host, robot=robot)
    if host_bundle.kind != "flow-matching":
        raise BundleError(f"{host}: an RTC host is a 'flow-matching' bundle, this one holds a {host_bundle.kind!r}")
    try:
        RTCSampler(host_bundle.policy, rtc)
    except RTCError as exc:
        raise BundleError(f"{path}: the RTC config does not fit the host {host}: {exc}") from exc
    recipe = _json_ready("recipe", recipe)
    path.mkdir(parents=True, exist_ok=True)
    reference = Path(os.path.relpath(host.resolve(), path.resolve())).as_posix()
    meta = {"format": BUNDLE_FORMAT, "robot": robot, "kind": "rtc", "host": reference, "rtc": asdict(rtc)}
    _write_meta(path, meta, recipe)
    return path


def save_preference_report(path: str | Path, report: dict[str, Any]) -> Path:
    """Write `report` (JSON-ready) as `path/preference.json`, the folder of the bundle the
    preference stage made (or would have made: with no preference pair it writes no bundle, and
    the folder holds the report alone). Returns the file."""
    report = _json_ready("report", report)
    if report is None:
        raise BundleError(f"{path}: a preference report is a dict, got None")
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    (path / PREFERENCE_REPORT).write_text(json.dumps(report, indent=2) + "\n")
    return path / PREFERENCE_REPORT


def save_derived(
    path: str | Path,
    bundle: Bundle,
    policy: ChunkPolicy,
    *,
    recipe: dict[str, Any] | None = None,
    report: dict[str, Any] | None = None,
) -> Path:
    """Write `policy`, a fine-tuned copy of `bundle`'s policy (DPO, SFT), as a bundle with
    everything else of `bundle`: robot, kind, tokenizer, normalizer, layout, handoff flag, and
    for kind "rtc" the RTCSampler's config (its host, whose weights changed, goes to
    `path/host/`, a flow-matching bundle the RTC bundle refers to). `recipe` is recorded as in
    `save_bundle`; `report`, the preference stage's report, goes to `path/preference.json`."""
    recipe, report = _json_ready("recipe", recipe), _json_ready("report", report)
    path = Path(path)
    common = dict(robot=bundle.robot, tokenizer=bundle.tokenizer, normalizer=bundle.normalizer, layout=bundle.layout,
                  handoff_active=bundle.handoff_active, recipe=recipe)  # fmt: skip
    if bundle.kind == "rtc":
        if not isinstance(policy, RTCSampler):
            raise BundleError(f"an 'rtc' bundle saves an RTCSampler, got a {type(policy).__name__}")
        host = save_bundle(path / DERIVED_HOST, kind="flow-matching", policy=policy.host, **common)
        save_rtc_bundle(path, host=host, rtc=policy.config, recipe=recipe)
    else:
        save_bundle(path, kind=bundle.kind, policy=policy, **common)
    if report is not None:
        save_preference_report(path, report)
    return path


def _read(path: Path) -> str:
    try:
        return path.read_text()
    except FileNotFoundError as exc:
        raise BundleError(f"{path}: missing") from exc


def _read_json(path: Path) -> Any:
    try:
        return json.loads(_read(path))
    except json.JSONDecodeError as exc:
        raise BundleError(f"{path}: corrupt ({exc})") from exc


def _read_meta(meta_path: Path) -> dict[str, Any]:
    """bundle.json of a bundle folder, its format checked."""
    meta = _read_json(meta_path)
    if not isinstance(meta, dict):
        raise BundleError(f"{meta_path}: corrupt (a {type(meta).__name__}, not a JSON object)")
    if meta.get("format") != BUNDLE_FORMAT:
        raise BundleError(f"{meta_path}: format {meta.get('format')!r}, expected {BUNDLE_FORMAT!r}")
    return meta


def _missing_bundle(path: Path, robot: str) -> BundleError:
    """The error for a folder without bundle.json: where the bundles come from."""
    message = f"{path / 'bundle.json'}: missing"
    if (path / PREFERENCE_REPORT).is_file():
        return BundleError(f"{message}; the preference stage made no bundle here, {path / PREFERENCE_REPORT} says why")
    return BundleError(
        f"{message}; a source checkout of bicpo-wbc ships every bundle, and "
        f"`python -m bicpo_wbc.pipeline --robot {robot} --out runs/{robot}` builds them into runs/{robot}/bundles"
    )


def load_bundle(path: str | Path, *, robot: str, kind: str | None = None) -> Bundle:
    """Load a bundle for `robot` (and `kind`, if given), or raise BundleError naming the file.
    An RTC bundle loads its host's weights from the host folder it names."""
    path = Path(path)
    meta_path = path / "bundle.json"
    if not meta_path.is_file():
        raise _missing_bundle(path, robot)
    meta = _read_meta(meta_path)
    if meta.get("robot") != robot:
        raise BundleError(f"{meta_path}: built for robot {meta.get('robot')!r}, not {robot!r}")
    if kind is not None and meta.get("kind") != kind:
        raise BundleError(f"{meta_path}: holds a {meta.get('kind')!r} policy, not {kind!r}")
    if meta.get("kind") not in KINDS:
        raise BundleError(f"{meta_path}: unknown policy kind {meta.get('kind')!r}; known: {list(KINDS)}")
    report_path = path / PREFERENCE_REPORT
    report = _read_json(report_path) if report_path.is_file() else None
    provenance = dict(recipe=meta.get("recipe"), commit=meta.get("commit"), preference_report=report)
    if meta["kind"] == "rtc":
        return _load_rtc(path, meta, robot, provenance)
    try:
        layout = PairLayout(**{k: tuple(v) if isinstance(v, list) else v for k, v in meta["layout"].items()})
        tokenizer = WordTokenizer.from_json(_read(path / "tokenizer.json"))
        normalizer = Normalizer.from_json(_read(path / "normalizer.json"))
        policy = load_checkpoint(path / "policy", POLICY_CLASSES[meta["kind"]])
        handoff_active = bool(meta["handoff_active"])
    except CheckpointError as exc:
        raise BundleError(str(exc)) from exc
    except (KeyError, TypeError, ValueError) as exc:
        raise BundleError(f"{path}: corrupt bundle ({type(exc).__name__}: {exc})") from exc
    return Bundle(robot=robot, kind=meta["kind"], policy=policy, tokenizer=tokenizer, normalizer=normalizer,
                  layout=layout, handoff_active=handoff_active, **provenance)  # fmt: skip


def _load_rtc(path: Path, meta: dict[str, Any], robot: str, provenance: dict[str, Any]) -> Bundle:
    """An RTC bundle: the flow-matching bundle at `path / meta["host"]`, wrapped in RTCSampler (the
    reference is relative to where the bundle's folder really is, so a link to it loads too)."""
    meta_path = path / "bundle.json"
    if not isinstance(meta.get("host"), str) or not isinstance(meta.get("rtc"), dict):
        raise BundleError(f"{meta_path}: an 'rtc' bundle names its host bundle ('host') and its RTC config ('rtc')")
    host = Path(os.path.normpath(path.resolve() / meta["host"]))
    try:
        host_bundle = load_bundle(host, robot=robot, kind="flow-matching")
    except BundleError as exc:
        raise BundleError(f"{meta_path}: its host {meta['host']!r} ({host}) does not load: {exc}") from exc
    try:
        policy = RTCSampler(host_bundle.policy, RTCConfig(**meta["rtc"]))
    except (TypeError, ValueError) as exc:  # RTCError is a ValueError
        raise BundleError(f"{meta_path}: corrupt RTC config ({type(exc).__name__}: {exc})") from exc
    return Bundle(robot=robot, kind="rtc", policy=policy, tokenizer=host_bundle.tokenizer,
                  normalizer=host_bundle.normalizer, layout=host_bundle.layout,
                  handoff_active=host_bundle.handoff_active, host=host, **provenance)  # fmt: skip
