"""Bone maps: which bone of a rig plays which of the 45 model joints (numpy-free, no bpy).

A bone map preset is a JSON file (``presets/bonemaps/*.json`` bundled with the extension,
or the user's own, saved from the UI into the extension's user folder)::

    {
      "format": 1,
      "name": "Mixamo",
      "description": "Adobe Mixamo characters (mixamorig: prefix or none)",
      "sides": {"side": ["Left", "Right"]},
      "joints": {
        "Spine":            ["Spine"],
        "{Side}Shoulder":   ["{side}Shoulder"],
        "{Side}HandIndex1": ["{side}HandIndex1", "{side}_index_01"]
      }
    }

* ``joints`` maps a joint name (one of ``skeleton.JOINTS``) to the bone's spellings, the
  preferred first. A key starting with ``{Side}`` stands for both ``Left…`` and ``Right…``.
* ``sides`` gives each placeholder used in the spellings its (left, right) values, e.g.
  ``{"side": ["L", "R"]}`` for ``upper_arm.{side}`` -> ``upper_arm.L`` / ``upper_arm.R``.
* Joints the preset leaves out are simply not driven (partial maps are fine).
* ``"mapped_parents": true`` is for control rigs whose FK controls are chained through
  constraint-driven helper bones (Rigify's generated rig): the solver then propagates through
  the mapped bones (``retarget.with_mapped_parents``).
* ``"pose_properties"`` sets custom properties of pose bones before solving, e.g. the FK
  switches of a control rig: ``{"upper_arm_parent.{side}": {"IK_FK": 1.0}}``.
* ``"companions"`` names bones that turn together with a joint's bone (same armature-space
  rotation), e.g. ``{"{Side}Hand": ["Palm1.{side}", "Palm3.{side}"]}`` for a rig whose
  finger groups hang from sibling palm bones.
* ``"exact": true`` (what the UI saves) means the spellings are the exact bone names of one
  rig: :func:`resolve` with ``strict=True`` then reports any that the armature lacks.

Matching a spelling against an armature's bone names: exact first, then ignoring case and
any namespace prefix (``mixamorig:``, ``Armature|``), so one preset covers prefixed and
unprefixed exports. A bone is used for one joint only.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from ..common.errors import BoneMapError
from ..common.files import parse_json
from .skeleton import JOINTS
from .. import PACKAGE_DIR

FORMAT = 1
#: Folder of the bundled presets (``presets/bonemaps`` at the extension's root).
BUNDLED_DIR = PACKAGE_DIR.parent / "presets" / "bonemaps"
_SIDES = ("Left", "Right")


@dataclass(frozen=True)
class BoneMapPreset:
    """A parsed preset. joints: joint name -> bone spellings (placeholders expanded),
    in skeleton order. source: the file it came from (None if built in memory)."""

    name: str
    joints: dict[str, tuple[str, ...]]
    description: str = ""
    exact: bool = False
    user: bool = False
    source: Path | None = field(default=None, compare=False)
    mapped_parents: bool = False
    pose_properties: dict[str, dict[str, float]] = field(default_factory=dict)
    companions: dict[str, tuple[str, ...]] = field(default_factory=dict)  # joint -> spellings


@dataclass(frozen=True)
class Resolution:
    """A preset applied to one armature. mapping: joint -> bone name, in skeleton order;
    unmapped: joints left without a bone; missing: (joint, spelling) the preset names but the
    armature lacks (only meaningful for exact presets); score: number of mapped joints."""

    preset: str
    mapping: dict[str, str]
    unmapped: tuple[str, ...]
    missing: tuple[tuple[str, str], ...]
    coverage: float  # mapped joints / joints the preset lists
    mapped_parents: bool = False
    pose_properties: dict[str, dict[str, float]] = field(default_factory=dict)  # bones present only
    companions: dict[str, tuple[str, ...]] = field(default_factory=dict)  # mapped bone -> bones

    @property
    def score(self) -> int:
        return len(self.mapping)


def _where(source) -> str:
    return f"{source}: " if source else ""


def parse_preset(data, source=None, *, user: bool = False) -> BoneMapPreset:
    """Validate a preset's JSON data (a dict) and expand its side placeholders.
    BoneMapError names the file and the offending joint, spelling or field."""
    w = _where(source)
    if not isinstance(data, dict):
        raise BoneMapError(f"{w}a bone map must be a JSON object")
    if data.get("format", FORMAT) != FORMAT:
        raise BoneMapError(f"{w}unsupported bone map format {data.get('format')!r} (expected {FORMAT})")
    name = data.get("name")
    if not isinstance(name, str) or not name.strip():
        raise BoneMapError(f"{w}bone map needs a non-empty \"name\"")
    sides = data.get("sides", {})
    if not isinstance(sides, dict) or not all(
            isinstance(v, list) and len(v) == 2 and all(isinstance(s, str) for s in v)
            for v in sides.values()):
        raise BoneMapError(f"{w}\"sides\" must map each placeholder to [left, right] strings")
    joints_in = data.get("joints")
    if not isinstance(joints_in, dict) or not joints_in:
        raise BoneMapError(f"{w}bone map {name!r} has no \"joints\"")
    expanded = _expand(joints_in, sides, w)
    companions_in = data.get("companions", {})
    if not isinstance(companions_in, dict):
        raise BoneMapError(f"{w}\"companions\" must map joints to lists of bone names")
    companions = {j: tuple(v) for j, v in _expand(companions_in, sides, w).items()}
    stray = [j for j in companions if j not in expanded]
    if stray:
        raise BoneMapError(f"{w}companions given for joints the map does not list: {', '.join(stray)}")
    owner: dict[str, str] = {}
    roles = list(expanded.items()) + [(f"{j} (companion)", v) for j, v in companions.items()]
    for joint, spellings in roles:
        for s in spellings:
            if owner.setdefault(s, joint) != joint:
                raise BoneMapError(f"{w}bone name {s!r} is given for two joints: "
                                   f"{owner[s]} and {joint}")
    ordered = {j: tuple(expanded[j]) for j in JOINTS if j in expanded}
    return _finish(data, name, ordered, sides, w, user, source, companions)


def _expand(joints_in: dict, sides: dict, w: str) -> dict[str, list[str]]:
    """``{Side}`` keys to Left/Right joints, side placeholders in spellings to their values."""
    expanded: dict[str, list[str]] = {}
    for key, spellings in joints_in.items():
        if isinstance(spellings, str):
            spellings = [spellings]
        if not isinstance(spellings, list) or not spellings or not all(
                isinstance(s, str) and s for s in spellings):
            raise BoneMapError(f"{w}joint {key!r}: expected a bone name or a list of bone names")
        variants = ([(key.replace("{Side}", s), i) for i, s in enumerate(_SIDES)]
                    if "{Side}" in key else [(key, None)])
        for joint, side in variants:
            if joint not in JOINTS:
                raise BoneMapError(f"{w}unknown joint {joint!r} (the 45 joints are "
                                   f"Spine…Head, Left/Right Shoulder…HandPinky3)")
            if joint in expanded:
                raise BoneMapError(f"{w}joint {joint!r} is listed twice")
            out = []
            for s in spellings:
                for ph in re.findall(r"\{(\w+)\}", s):
                    if ph not in sides:
                        raise BoneMapError(f"{w}joint {joint!r}: spelling {s!r} uses "
                                           f"{{{ph}}}, which \"sides\" does not define")
                    if side is None:
                        raise BoneMapError(f"{w}joint {joint!r} is on the midline but its "
                                           f"spelling {s!r} has a side placeholder")
                    s = s.replace(f"{{{ph}}}", sides[ph][side])
                out.append(s)
            expanded[joint] = out
    return expanded


def _finish(data, name, ordered, sides, w, user, source, companions) -> BoneMapPreset:
    props_in = data.get("pose_properties", {})
    if not isinstance(props_in, dict):
        raise BoneMapError(f"{w}\"pose_properties\" must map bone names to {{property: number}}")
    pose_props: dict[str, dict[str, float]] = {}
    for bone, values in props_in.items():
        if not isinstance(values, dict) or not all(
                isinstance(k, str) and isinstance(v, (int, float)) and not isinstance(v, bool)
                for k, v in values.items()):
            raise BoneMapError(f"{w}pose_properties of {bone!r}: expected {{property: number}}")
        placeholders = re.findall(r"\{(\w+)\}", bone)
        for ph in placeholders:
            if ph not in sides:
                raise BoneMapError(f"{w}pose_properties bone {bone!r} uses {{{ph}}}, which "
                                   f"\"sides\" does not define")
        for side in ((0, 1) if placeholders else (None,)):
            name_b = bone
            for ph in placeholders:
                name_b = name_b.replace(f"{{{ph}}}", sides[ph][side])
            pose_props[name_b] = {k: float(v) for k, v in values.items()}
    return BoneMapPreset(name.strip(), ordered, str(data.get("description", "")),
                         bool(data.get("exact", False)), user,
                         Path(source) if source else None,
                         bool(data.get("mapped_parents", False)), pose_props, companions)


def load_preset(path, *, user: bool = False) -> BoneMapPreset:
    """Read one preset file. BoneMapError (naming the file) if unreadable or invalid."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise BoneMapError(f"{path}: bone map file not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise BoneMapError(f"{path}: cannot read bone map: {err}") from None
    data = parse_json(text, path, BoneMapError)
    return parse_preset(data, path, user=user)


def load_presets(user_dir=None, *, errors: list[str] | None = None) -> list[BoneMapPreset]:
    """The bundled presets (sorted by file name), then the user's (``user_dir/*.json``).

    Two presets with the same name are an error naming both files. With ``errors`` given,
    bad *user* files are skipped and their messages appended instead (so one broken file
    does not hide every preset in the UI); bundled presets always raise.
    """
    presets = [load_preset(p) for p in sorted(BUNDLED_DIR.glob("*.json"))]
    if user_dir is not None and Path(user_dir).is_dir():
        for p in sorted(Path(user_dir).glob("*.json")):
            try:
                presets.append(load_preset(p, user=True))
            except BoneMapError as err:
                if errors is None:
                    raise
                errors.append(str(err))
    seen: dict[str, BoneMapPreset] = {}
    kept = []
    for p in presets:
        key = p.name.casefold()
        if key in seen:
            msg = (f"two bone maps are named {p.name!r}: {seen[key].source} and {p.source}; "
                   f"rename one")
            if errors is None or not p.user:
                raise BoneMapError(msg)
            errors.append(msg)
            continue
        seen[key] = p
        kept.append(p)
    return kept


def _normal(name: str) -> str:
    """Case and namespace-insensitive form: ``mixamorig:LeftArm`` -> ``leftarm``."""
    return re.split(r"[:|]", name)[-1].casefold()


def resolve(preset: BoneMapPreset, bone_names, *, strict: bool = False) -> Resolution:
    """Apply a preset to an armature's bone names (any iterable of str).

    Each joint takes its first spelling found: exact, else ignoring case and namespace
    prefixes. Bones already taken by an earlier joint (skeleton order) are skipped.
    strict: raise BoneMapError listing every spelling the armature lacks (for exact maps,
    where each joint names one bone) and when nothing at all is mapped.
    """
    names = list(bone_names)
    exact = set(names)
    loose: dict[str, list[str]] = {}
    for n in names:
        loose.setdefault(_normal(n), []).append(n)
    mapping: dict[str, str] = {}
    taken: set[str] = set()
    missing = []

    def find(spellings):
        for s in spellings:
            if s in exact and s not in taken:
                return s
            cands = [c for c in loose.get(_normal(s), []) if c not in taken]
            if len(cands) == 1:  # ambiguous loose matches (two namespaces) are not guessed
                return cands[0]
        return None

    for joint, spellings in preset.joints.items():
        found = find(spellings)
        if found is None:
            missing.append((joint, spellings[0]))
            continue
        mapping[joint] = found
        taken.add(found)
    unmapped = tuple(j for j in JOINTS if j not in mapping)
    if strict and (missing or not mapping):
        if missing:
            lst = ", ".join(f"{j} -> {s!r}" for j, s in missing)
            raise BoneMapError(f"bone map {preset.name!r} names bones this armature does not "
                               f"have: {lst}")
        raise BoneMapError(f"bone map {preset.name!r} maps none of this armature's bones")
    props = {b: v for b, v in preset.pose_properties.items() if b in exact}
    companions = {}
    for joint, spellings in preset.companions.items():
        if joint in mapping:
            found = []
            for s in spellings:
                hit = find([s])
                if hit is not None:
                    found.append(hit)
                    taken.add(hit)
            if found:
                companions[mapping[joint]] = tuple(found)
    return Resolution(preset.name, mapping, unmapped, tuple(missing),
                      len(mapping) / max(len(preset.joints), 1), preset.mapped_parents, props,
                      companions)


def detect(bone_names, presets: list[BoneMapPreset]) -> tuple[Resolution, list[Resolution]]:
    """Pick the preset that maps the most joints onto this armature.

    Ties go to the preset that finds more of what it lists (the more specific one), then to
    the earlier preset. Returns (best, every resolution best first). BoneMapError when no
    preset maps a single bone, naming a few of the armature's bones to help write a map.
    """
    names = list(bone_names)
    results = [resolve(p, names) for p in presets]
    ranked = sorted(range(len(results)),
                    key=lambda i: (-results[i].score, -results[i].coverage, i))
    ordered = [results[i] for i in ranked]
    if not ordered or ordered[0].score == 0:
        sample = ", ".join(repr(n) for n in names[:6]) + (" …" if len(names) > 6 else "")
        raise BoneMapError(
            f"no bone map preset matches this armature ({len(names)} bones: {sample or 'none'}); "
            f"map the joints by hand and save the map as a preset")
    return ordered[0], ordered


def preset_from_mapping(name: str, mapping: dict[str, str], description: str = "", *,
                        mapped_parents: bool = False) -> BoneMapPreset:
    """An exact preset from a joint -> bone mapping (what the UI edits)."""
    data = {"format": FORMAT, "name": name, "description": description, "exact": True,
            "mapped_parents": mapped_parents, "joints": {j: [b] for j, b in mapping.items() if b}}
    return parse_preset(data, None, user=True)


def _file_stem(name: str) -> str:
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", name.strip()).strip("._")
    return stem or "bonemap"


def save_user_preset(user_dir, preset: BoneMapPreset, *, overwrite: bool = False) -> Path:
    """Write ``preset`` as ``user_dir/<name>.json`` (atomically: a temporary file renamed
    into place, so a failed save leaves nothing half-written) and return the path.

    Refuses a name used by a bundled preset, and an existing user file unless ``overwrite``.
    ``user_dir`` must be the extension's user folder (``bpy.utils.extension_path_user``),
    never the extension's own folder: saving into the bundled folder is refused.
    """
    user_dir = Path(user_dir)
    if user_dir.resolve() == BUNDLED_DIR.resolve() or BUNDLED_DIR.resolve() in user_dir.resolve().parents:
        raise BoneMapError(f"{user_dir}: user bone maps go to the extension's user folder, "
                           f"not into the bundled presets")
    bundled = {p.name.casefold() for p in load_presets()}
    if preset.name.casefold() in bundled:
        raise BoneMapError(f"{preset.name!r} is the name of a bundled bone map; choose another name")
    if not preset.joints:
        raise BoneMapError(f"bone map {preset.name!r} maps no joints: nothing to save")
    path = user_dir / f"{_file_stem(preset.name)}.json"
    if path.exists() and not overwrite:
        existing = load_preset(path, user=True)
        if existing.name.casefold() != preset.name.casefold():
            raise BoneMapError(f"{path} already holds the bone map {existing.name!r}")
        raise BoneMapError(f"{path}: a user bone map named {preset.name!r} exists (overwrite it?)")
    data = {"format": FORMAT, "name": preset.name, "description": preset.description,
            "exact": preset.exact, "mapped_parents": preset.mapped_parents,
            "pose_properties": preset.pose_properties,
            "joints": {j: list(s) for j, s in preset.joints.items()}}
    user_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=user_dir, prefix=".bonemap-", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(data, fh, indent=2)
            fh.write("\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
