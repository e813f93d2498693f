"""Motion libraries: real captured motion in the model's space, for motion matching.

Runs inside Blender too (the add-on builds libraries from BVH files and actions), so it uses
numpy and the standard library only.

A library is ``positions (N, 45, 3)`` float32 at 20 fps in model space (``skeleton.JOINTS``,
Hips-relative, BVH axes, Y up, centimetres) cut into clips (``clip_starts``), a joint mask
(joints the sources really carry; the others are filled in and the search ignores them),
the reference bone lengths every clip was re-proportioned to, and a JSON manifest (sources,
frame counts, licence per source, format version). Decisions (``docs/matching.md``,
"Motion library"):

* **Units.** A clip whose arm chain (upper arm + forearm, mean of both sides) is shorter
  than 5 units is taken to be in metres and scaled by 100; anything else is taken as
  centimetres (the BEAT, Trinity and ZEGGS captures are).
* **Filled joints.** Processed parent first. A joint the source lacks that lies between two
  joints it has along the primary chain (Spine1-3, Neck, Neck1 between Spine and Head; a
  Shoulder between Spine3 and Arm) takes its place on the Trinity rest chain between them,
  turned (smallest rotation) and scaled so that the chain's ends land on the two carried
  joints. A joint with nothing carried below it (fingers, a missing Head) takes its Trinity rest offset, turned by the smallest
  rotation that carries the Trinity rest direction of the nearest bone above it onto that
  bone's direction in the frame, and scaled by that bone's length ratio; "that bone" is the
  nearest one whose both ends are carried, so a filled hand keeps its rest shape. Twist is
  unknown from positions, so filled fingers only follow the forearm; they are masked out.
* **Joints on their parent.** A mapped joint whose bone is shorter than 1 % of the arm
  chain (PyMO's HandThumb1 sits exactly on the Hand) carries no direction: it is filled in
  and masked out as if the source lacked it (``joints_on_parent`` in the manifest).
* **Proportions.** Every clip is re-proportioned to one reference skeleton, the first
  clip's own bone lengths (median over its frames, after unit scaling and filling): each
  bone vector ``p[j] - p[parent]`` is scaled by ``reference / clip median`` and the chain
  rebuilt from the Hips outwards, so directions are kept and the lengths become the
  reference's. A clip whose lengths already are the reference's is stored unchanged, so a
  library of one source holds exactly that source's positions.
* **Mirroring.** A mirrored copy (``skeleton.mirror_positions`` of the re-proportioned clip)
  is its own clip, right after its original. Its left and right bone lengths are the
  reference's swapped.
"""

from __future__ import annotations

from .sources import (
    audio_beside,
    build,
    derive_idle,
    find_sources,
    from_clips,
    map_joints,
    source_positions,
    source_speech,
)
from .data import (
    BUNDLED_LIBRARY,
    FORMAT,
    FORMAT_VERSION,
    FPS,
    MAX_FRAMES,
    SPEECH_DIMS,
    SPEECH_FEATURES,
    LibraryCancelled,
    MotionLibrary,
    describe,
)
from .edit import frames_near, mirror_partner, without_frames
from .npz import load, save

__all__ = ["BUNDLED_LIBRARY", "FORMAT", "FORMAT_VERSION", "FPS", "MAX_FRAMES", "SPEECH_DIMS", "SPEECH_FEATURES", "LibraryCancelled", "MotionLibrary", "audio_beside", "build", "derive_idle", "describe", "find_sources", "frames_near", "from_clips", "load", "map_joints", "mirror_partner", "save", "source_positions", "source_speech", "without_frames"]
