"""A fleet on disk: which bags are whose, and how to read them (`fleet.yaml`, schema in the README).

Layouts accepted:
  - a folder with `fleet.yaml`, or the YAML file itself: `demonstrators: {id: bag | folder of bags |
    [bag, ...]}` plus the settings of `FleetOptions`; bag paths are relative to the manifest and must
    lie inside its folder unless `allow_outside_paths` is given by the user (never by the file);
  - a folder without one, whose sub-folders (or .mcap/.db3 files) are one demonstrator each (a
    sub-folder with no bag in it, such as a labels folder, is not a demonstrator).
Demonstrator ids are plain names (letters, digits, `_`, `-`): they become file names of outputs.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from hetero_il_ros.bag_io.fleet_options import DEFAULTS, MANIFEST_KEYS, FleetOptions, coerce

MANIFEST = "fleet.yaml"
VERSION = 1
FREE_FORM = ("recording", "curation")  # written by `hetero-il record` and `export`, read by people
KEYS = ("version", "demonstrators", *MANIFEST_KEYS, *FREE_FORM)
_ID = re.compile(r"[A-Za-z0-9_-]+")
BAG_SUFFIXES = (".mcap", ".db3")


class ManifestError(ValueError):
    """The fleet description is wrong; the message names the file and the key."""


class OutputInFleetError(ValueError):
    """An output path is, or lies inside, what a fleet is read from; the message names both."""


@dataclass(frozen=True)
class Fleet:
    bags: dict[str, tuple[Path, ...]]  # demonstrator id -> its bags, in the order given (time order)
    root: Path
    options: FleetOptions = DEFAULTS
    manifest: Path | None = None
    recording: dict = field(default_factory=dict)

    @property
    def labels_dir(self) -> Path | None:
        return Path(self.options.oracle_labels) if self.options.oracle_labels else None


def check_id(demo_id: Any, where: str) -> str:
    if isinstance(demo_id, bool) or not isinstance(demo_id, (str, int)) or not _ID.fullmatch(str(demo_id)):
        raise ManifestError(
            f"{where}: demonstrator id {demo_id!r} is not a plain name (letters, digits, '_', '-'): rename it"
        )
    return str(demo_id)


def inside(root: Path, name: str) -> Path:
    """`root / name`, refused unless it stays inside `root` (output paths made from ids)."""
    path = root / name
    if not path.resolve().is_relative_to(root.resolve()):
        raise ManifestError(f"{name!r} would write outside {root}: refused")
    return path


def find_fleet(location: str | Path, given: dict[str, Any] | None = None) -> Fleet:
    """The fleet at `location`; `given` settings (command line, node parameters) override fleet.yaml's."""
    location = Path(location)
    given = dict(given or {})
    if not location.exists():
        raise FileNotFoundError(f"fleet {location} does not exist (give a folder of bags or a fleet.yaml manifest)")
    if location.is_file() and location.suffix in BAG_SUFFIXES:
        raise ManifestError(
            f"{location} is one bag, and a fleet compares demonstrators: give the folder with one bag (or "
            "sub-folder) per demonstrator, or a fleet.yaml naming each one's bags"
        )
    manifest = location if location.is_file() else location / MANIFEST
    if manifest.is_file():
        return _from_manifest(manifest, given)
    if location.suffix.lower() in (".yaml", ".yml"):
        raise FileNotFoundError(f"manifest {location} does not exist")
    bags = {}
    for child in sorted(location.iterdir()):
        if child.name.startswith(".") or not (child.is_dir() or child.suffix in BAG_SUFFIXES):
            continue
        try:
            found = bags_at(child, str(child))
        except ManifestError:  # no bag in it (labels, notes): not a demonstrator
            continue
        bags[check_id(child.stem if child.is_file() else child.name, str(child))] = found
    if not bags:
        raise FileNotFoundError(
            f"{location}: no bags found (expected one sub-folder or .mcap/.db3 file per demonstrator)"
        )
    _each_bag_once(bags, str(location))
    return Fleet(bags, location, DEFAULTS.replace(**given))


def _each_bag_once(bags: dict[str, tuple[Path, ...]], where: str) -> None:
    """ManifestError when one bag (after links) is named twice: under two demonstrators it would make
    one operator's recording look like two equally skilled operators, and twice under one it would
    count that recording double."""
    owner: dict[Path, tuple[str, Path]] = {}
    for demo_id, paths in bags.items():
        for path in paths:
            real = path.resolve()
            if real in owner:
                first, named = owner[real]
                whom = f"both {first!r} and {demo_id!r} name" if first != demo_id else f"{demo_id!r} names twice"
                given = f" (as {named} and {path})" if named != path else ""
                raise ManifestError(
                    f"{where}: {whom} the bag {real}{given}: each demonstrator is one "
                    "operator's own recordings, each bag read once; fix the fleet so every bag appears once"
                )
            owner[real] = (demo_id, path)


def refuse_output_in_fleet(out: str | Path, location: str | Path, given: dict[str, Any] | None, what: str) -> None:
    """OutputInFleetError when `out` is, or lies inside, what the fleet at `location` is read from: a bag,
    its labels, or the folder given as the fleet (a manifest file given instead names its bags, so the
    folder it sits in may hold other things). A run's files among the recordings mix with them, and a
    folder of bags read without fleet.yaml takes every sub-folder holding a bag (a scored-bags export)
    for a demonstrator. A location that is not a fleet is left to the reader, which says what is wrong."""
    try:
        fleet = find_fleet(location, given)
    except (OSError, ManifestError):
        return
    target = Path(out).resolve()
    inputs = [("bag", b) for bags in fleet.bags.values() for b in bags]  # the most particular one is named
    if fleet.labels_dir is not None:
        inputs.append(("labels folder", fleet.labels_dir))
    if Path(location).is_dir():
        inputs.append(("folder", fleet.root))
    for kind, path in inputs:
        if target.is_relative_to(path.resolve()):
            raise OutputInFleetError(
                f"{what} {out} lies inside the fleet's {kind} {path}: nothing is written among the recordings "
                f"a run reads; choose a folder outside {fleet.root}"
            )


def _from_manifest(manifest: Path, given: dict[str, Any]) -> Fleet:
    try:
        doc = yaml.safe_load(manifest.read_text())
    except yaml.YAMLError as err:
        raise ManifestError(f"{manifest}: not valid YAML: {err}") from err
    except UnicodeDecodeError as err:
        raise ManifestError(f"{manifest}: not a text file, so not a fleet.yaml manifest ({err.reason})") from err
    doc = {} if doc is None else doc
    if not isinstance(doc, dict):
        raise ManifestError(f"{manifest}: expected a mapping of keys ({', '.join(KEYS)})")
    unknown = [str(k) for k in doc if k not in KEYS]
    if unknown:
        raise ManifestError(f"{manifest}: unknown key(s) {', '.join(unknown)}; known keys: {', '.join(KEYS)}")
    version = doc.get("version", VERSION)
    if version != VERSION or isinstance(version, bool):
        raise ManifestError(f"{manifest}: version {version!r} is not supported (this reader knows version {VERSION})")
    for key in FREE_FORM:
        if not isinstance(doc.get(key, {}), dict):
            raise ManifestError(f"{manifest}: {key} must be a mapping")
    settings = {k: coerce(k, doc[k], f"{manifest}: key") for k in MANIFEST_KEYS if k in doc}
    outside = given.get("allow_outside_paths", False)
    root = manifest.parent
    if "oracle_labels" in settings:  # the file's own labels: relative to it, and confined like its bags
        settings["oracle_labels"] = str(_resolve(root, settings["oracle_labels"], "oracle_labels", manifest, outside))
    demos = doc.get("demonstrators")
    if not isinstance(demos, dict) or not demos:
        raise ManifestError(f"{manifest}: needs a non-empty mapping 'demonstrators: {{id: bag path, ...}}'")
    bags = {}
    for key, value in demos.items():
        demo_id = check_id(key, f"{manifest}: demonstrators")
        where = f"{manifest}: demonstrators.{demo_id}"
        entries = value if isinstance(value, list) else [value]
        if not entries or not all(isinstance(e, str) and e for e in entries):
            raise ManifestError(f"{where} must be a bag path, a folder of bags or a list of bag paths, got {value!r}")
        found: list[Path] = []
        for entry in entries:
            found += bags_at(_resolve(root, entry, f"demonstrators.{demo_id}", manifest, outside), where)
        bags[demo_id] = tuple(found)
    _each_bag_once(bags, f"{manifest}: demonstrators")
    return Fleet(bags, root, DEFAULTS.replace(**{**settings, **given}), manifest, dict(doc.get("recording") or {}))


def _resolve(root: Path, entry: str, key: str, manifest: Path, outside: bool) -> Path:
    path = root / entry
    if not path.exists():
        raise ManifestError(f"{manifest}: {key}: {entry} does not exist (looked for {path})")
    if not outside and not path.resolve().is_relative_to(root.resolve()):
        raise ManifestError(
            f"{manifest}: {key}: {entry} lies outside the manifest's folder {root}: refused "
            "(pass --allow-outside-paths, or the parameter allow_outside_paths, if you mean it)"
        )
    return path


def is_bag(path: Path) -> bool:
    """A rosbag2 bag: a .mcap/.db3 file, or a folder with metadata.yaml or storage files in it."""
    if path.is_file():
        return path.suffix in BAG_SUFFIXES
    return (path / "metadata.yaml").is_file() or any(
        f.suffix in BAG_SUFFIXES or ".mcap." in f.name for f in path.iterdir()
    )


def bags_at(path: Path, where: str) -> tuple[Path, ...]:
    """The bag at `path`, or every bag in the folder `path` (sorted by name: one session each)."""
    if is_bag(path):
        return (path,)
    if path.is_dir():
        found = tuple(c for c in sorted(path.iterdir()) if not c.name.startswith(".") and is_bag(c))
        if found:
            return found
    raise ManifestError(f"{where}: {path} is neither a bag nor a folder of bags")
