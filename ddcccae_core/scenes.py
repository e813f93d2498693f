"""Scene files: several characters, each with its own rig, voice and placement (standard library).

``addon/batch.py scene SCENE.toml --out scene.blend`` reads one of these; it runs inside
Blender, so this module uses the standard library only. Every key, type, range and path is
checked before anything is imported or written; a mistake is one :class:`SceneError` that
names the file and the character. ``docs/blender.md``, "Scenes with several speakers", has the
format; ``examples/dialogue.toml`` is one.

    [scene]
    fps = 25                     # optional, 1..1000 (default: the first rig's, else 24)
    look_at_speaker = false      # optional: listeners turn their heads towards the speaker

    [[characters]]
    name = "Host"                # optional (default: the audio file's stem), unique
    rig = "genea2020_gesturer.fbx"   # FBX / glTF / GLB file; the same file may serve twice
    audio = "dialogue_host.ogg"  # this character's own voice: silent where the others speak
    location = [-0.6, 0.0, 0.0]  # metres, Blender axes (Z up)
    rotation = [0.0, 0.0, -90.0] # degrees, XYZ Euler
    style = "matched"            # optional, as batch.py generate: style, library, variety,
    seed = 0                     # seed, amplitude, rest, pause_seconds, bone_map,
    simplify = 1.0               # simplify (degrees, 0..45; 0 = a key every frame)
    cues = ["wave@2.5"]          # gesture cues, seconds of this character's audio (a listener too)

Relative paths resolve against the scene file's folder.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

from .common import limits
from .motion import rig_files
from .common.errors import GestureError

RIG_SUFFIXES = (".fbx", ".glb", ".gltf")
MAX_CHARACTERS = 16
#: metres from the origin a character may be placed (a room, not a city)
MAX_DISTANCE_M = 1000.0
_SCENE_KEYS = {"fps", "look_at_speaker"}
_CHARACTER_KEYS = {"name", "rig", "audio", "location", "rotation", "style", "library", "variety",
                   "seed", "amplitude", "rest", "pause_seconds", "bone_map", "simplify", "cues"}
_STYLES = ("matched", "model")


class SceneError(GestureError):
    """A scene file that cannot be used; the message names the file and the entry."""


@dataclass(frozen=True)
class Character:
    """One character: rig and audio (absolute paths), placement (metres; degrees XYZ Euler),
    and its generation options (as ``batch.py generate`` takes them)."""

    name: str
    rig: Path
    audio: Path
    location: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    style: str = "matched"
    library: str = ""
    variety: float = 0.5
    seed: int = 0
    amplitude: float = 1.0
    rest: bool = True
    pause_seconds: float = 0.7
    bone_map: str = ""
    simplify: float = 0.0
    cues: tuple = ()


@dataclass(frozen=True)
class Scene:
    """A checked scene file: its path, the frame rate (None: the rig's) and the characters."""

    path: Path
    fps: float | None
    characters: tuple[Character, ...]
    look_at_speaker: bool = False

    def inputs(self) -> list[Path]:
        """Every file the scene reads (no output may be one of them)."""
        out = [self.path]
        for c in self.characters:
            out += [c.rig, c.audio]
            if c.library.lower().endswith(".npz"):
                out.append(Path(c.library))
        return out


def _fail(path: Path, where: str, message: str) -> SceneError:
    return SceneError(f"{path}: {where}: {message}")


def _file(path: Path, where: str, value, key: str, suffixes=None) -> Path:
    if not isinstance(value, str) or not value.strip():
        raise _fail(path, where, f"{key} must be a file name, got {value!r}")
    p = Path(value)
    p = (p if p.is_absolute() else path.parent / p).absolute()
    if p.is_dir():
        raise _fail(path, where, f"{key} {p} is a folder, not a file")
    if not p.is_file():
        raise _fail(path, where, f"{key} {p}: file not found")
    if suffixes and p.suffix.lower() not in suffixes:
        raise _fail(path, where, f"{key} {p}: the file name must end in {' or '.join(suffixes)}")
    return p


def _triple(path: Path, where: str, c: dict, key: str, bound: float) -> tuple[float, float, float]:
    value = c.get(key, [0.0, 0.0, 0.0])
    ok = isinstance(value, list) and len(value) == 3 and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and abs(v) <= bound
        for v in value)
    if not ok:
        raise _fail(path, where, f"{key} must be three numbers within ±{bound:g}, got {value!r}")
    return tuple(float(v) for v in value)


def _number(path: Path, where: str, c: dict, key: str, default, lo, hi, *, integer=False):
    try:
        return limits.check_number(c.get(key, default), key, lo, hi, integer=integer)
    except GestureError as err:
        raise _fail(path, where, f"{err} (docs/limits.md)") from None


def load_scene(path) -> Scene:
    """Read and check a scene file (module docstring); SceneError for any mistake."""
    path = Path(path).absolute()
    if path.suffix.lower() != ".toml":
        raise SceneError(f"{path}: a scene file must end in .toml")
    if not path.is_file():
        raise SceneError(f"{path}: scene file not found")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise SceneError(f"{path}: not a text file (UTF-8 TOML)") from None
    except tomllib.TOMLDecodeError as err:
        raise SceneError(f"{path}: not valid TOML ({err})") from None
    unknown = set(data) - {"scene", "characters"}
    if unknown:
        raise SceneError(f"{path}: unknown table or key {sorted(unknown)[0]!r} (scene, characters)")
    head = data.get("scene", {})
    if not isinstance(head, dict) or set(head) - _SCENE_KEYS:
        bad = sorted(set(head) - _SCENE_KEYS)[0] if isinstance(head, dict) else head
        raise SceneError(f"{path}: [scene]: unknown key {bad!r} (fps, look_at_speaker)")
    look = head.get("look_at_speaker", False)
    if not isinstance(look, bool):
        raise SceneError(f"{path}: [scene]: look_at_speaker must be true or false, got {look!r}")
    fps = None
    if "fps" in head:
        fps = float(_number(path, "[scene]", head, "fps", None, limits.FPS_MIN, limits.FPS_MAX))
    chars = data.get("characters")
    if not isinstance(chars, list) or not chars:
        raise SceneError(f"{path}: no [[characters]]: a scene needs at least one")
    if len(chars) > MAX_CHARACTERS:
        raise SceneError(f"{path}: {len(chars)} characters, at most {MAX_CHARACTERS}")
    out, names = [], set()
    for i, c in enumerate(chars, 1):
        where = f"[[characters]] {i}"
        if not isinstance(c, dict):
            raise _fail(path, where, "must be a table")
        unknown = set(c) - _CHARACTER_KEYS
        if unknown:
            raise _fail(path, where, f"unknown key {sorted(unknown)[0]!r} ({', '.join(sorted(_CHARACTER_KEYS))})")
        for key in ("rig", "audio"):
            if key not in c:
                raise _fail(path, where, f"{key} is required")
        rig = _file(path, where, c["rig"], "rig", RIG_SUFFIXES)
        try:  # a broken or hostile rig is refused before Blender's importer reads it
            rig_files.check_rig_file(rig)
        except rig_files.RigFileError as err:
            raise _fail(path, where, f"rig {err}") from None
        audio = _file(path, where, c["audio"], "audio")
        name = c.get("name", audio.stem)
        if not isinstance(name, str) or not name.strip() or len(name) > 60:
            raise _fail(path, where, f"name must be text of 1 to 60 characters, got {name!r}")
        if name.lower() in names:
            raise _fail(path, where, f"name {name!r} is used twice")
        names.add(name.lower())
        where = f"{where} ({name})"
        style = c.get("style", "matched")
        if style not in _STYLES:
            raise _fail(path, where, f"style must be matched or model, got {style!r}")
        for key in ("library", "bone_map"):
            if not isinstance(c.get(key, ""), str):
                raise _fail(path, where, f"{key} must be text, got {c[key]!r}")
        library = c.get("library", "")
        if library and style != "matched":
            raise _fail(path, where, 'library applies to style = "matched" only')
        if library.lower().endswith(".npz"):
            library = str(_file(path, where, library, "library", (".npz",)))
        if not isinstance(c.get("rest", True), bool):
            raise _fail(path, where, f"rest must be true or false, got {c['rest']!r}")
        # gesture cues, "wave@2.5" (seconds of this character's audio): their names and times are
        # checked against the vocabulary and the audio when the scene is generated
        cues = c.get("cues", [])
        if not isinstance(cues, list) or not all(isinstance(x, str) for x in cues) or len(cues) > limits.MAX_CUES:
            raise _fail(path, where, f'cues must be a list of at most {limits.MAX_CUES} texts like "wave@2.5", got {cues!r}')
        out.append(Character(
            name=name, rig=rig, audio=audio,
            location=_triple(path, where, c, "location", MAX_DISTANCE_M),
            rotation=_triple(path, where, c, "rotation", 3600.0),
            style=style, library=library,
            variety=float(_number(path, where, c, "variety", 0.5, 0.0, 1.0)),
            seed=int(_number(path, where, c, "seed", 0, 0, limits.SEED_MAX, integer=True)),
            amplitude=float(_number(path, where, c, "amplitude", 1.0, limits.AMPLITUDE_MIN, limits.AMPLITUDE_MAX)),
            rest=c.get("rest", True),
            pause_seconds=float(_number(path, where, c, "pause_seconds", 0.7,
                                        limits.PAUSE_SECONDS_MIN, limits.PAUSE_SECONDS_MAX)),
            bone_map=c.get("bone_map", ""),
            simplify=float(_number(path, where, c, "simplify", 0.0, limits.SIMPLIFY_MIN_DEG, limits.SIMPLIFY_MAX_DEG)),
            cues=tuple(cues)))
    return Scene(path=path, fps=fps, characters=tuple(out), look_at_speaker=look)
