# SPDX-License-Identifier: GPL-3.0-or-later
"""The one place for differences between the Blender versions the extension supports (4.2 LTS+).

Measured on the bpy wheels 4.2.23 and 5.0.1 (see docs/blender.md):

- Actions: 4.2/4.3 keep F-curves in ``Action.fcurves`` (and ``Action.groups``). From 4.4 an
  Action holds layers -> keyframe strips -> one channelbag per action *slot*, and the
  animated ID picks its slot with ``AnimData.action_slot``; ``Action.fcurves`` is gone in 5.0.
- NLA strips name their slot too (``NlaStrip.action_slot``) from 4.4.
- The Video Sequencer's collections: ``sequence_editor.strips`` / ``strips_all`` from 4.4
  (5.0 has only these); ``sequences`` / ``sequences_all`` before.
- The EEVEE render engine id: ``BLENDER_EEVEE_NEXT`` in 4.2-4.5, ``BLENDER_EEVEE`` in 5.0.
- Compositing: 5.0 keeps it in a node group (``scene.compositing_node_group``); 4.2-4.5 in
  the scene's embedded ``node_tree`` (``use_nodes``).
- Video output: 5.0 wants ``image_settings.media_type = 'VIDEO'`` before ``file_format = 'FFMPEG'``.
- File-path properties of add-on property groups take ``//`` (relative to the .blend) only
  with the option ``PATH_SUPPORTS_BLEND_RELATIVE`` from 4.5 (else a warning on every set);
  4.2 has no such option and refuses to register a property that names it.

Everything else in the add-on calls these functions instead of testing versions itself.
"""

from __future__ import annotations

import bpy

#: Slotted (layered) actions: 4.4 and newer.
SLOTTED_ACTIONS: bool = bpy.app.version >= (4, 4, 0)
#: ``options=`` of a StringProperty(subtype='FILE_PATH') that may hold a ``//`` path.
BLEND_RELATIVE_PATH_OPTIONS: set[str] = (
    {'PATH_SUPPORTS_BLEND_RELATIVE'} if bpy.app.version >= (4, 5, 0) else set())


# ---------------------------------------------------------------------------------------------
# Video Sequencer

def sequencer_collection_names() -> tuple[str, str]:
    """(top-level strips, all strips incl. meta children) attribute names of ``SequenceEditor``.

    For ``UILayout.prop_search(..., scene.sequence_editor, name)``.
    """
    if "strips_all" in bpy.types.SequenceEditor.bl_rna.properties.keys():
        return "strips", "strips_all"
    return "sequences", "sequences_all"


def sequencer_strips(scene: bpy.types.Scene, *, include_meta_children: bool = False) -> list:
    """The scene's sequencer strips as a list (empty if the scene has no sequence editor).

    ``include_meta_children`` also returns the strips inside meta strips (``*_all``).
    """
    editor = scene.sequence_editor
    if editor is None:
        return []
    top, everything = sequencer_collection_names()
    return list(getattr(editor, everything if include_meta_children else top))


def new_sound_strip(scene: bpy.types.Scene, name: str, filepath: str, *, channel: int = 1,
                    frame_start: int = 1):
    """Add a sound strip for ``filepath`` starting at ``frame_start`` (creates the sequence editor)."""
    editor = scene.sequence_editor or scene.sequence_editor_create()
    collection = getattr(editor, sequencer_collection_names()[0])
    return collection.new_sound(name, filepath, channel, frame_start)


# ---------------------------------------------------------------------------------------------
# Actions, slots, F-curves

def assign_action(obj: bpy.types.ID, action: bpy.types.Action):
    """Make ``action`` the active action of ``obj``; return the slot used (None before 4.4).

    On 4.4+ the slot is the one named after the object if the action has it, else the
    first slot for objects, else a new one named after the object: a freshly made Action
    animates ``obj`` at once.
    """
    anim = obj.animation_data or obj.animation_data_create()
    if not SLOTTED_ACTIONS:
        action.id_root = 'OBJECT'
        anim.action = action
        return None
    slot = slot_for(obj, action)
    if slot is None:
        slot = action.slots.new(id_type='OBJECT', name=obj.name)
    anim.action = action
    anim.action_slot = slot
    return slot


def slot_for(obj: bpy.types.ID, action: bpy.types.Action):
    """The slot :func:`assign_action` would animate ``obj`` through (the one named after
    it, else the first for objects), without assigning anything; None before 4.4 or when
    the action has no such slot."""
    if not SLOTTED_ACTIONS:
        return None
    usable = [s for s in action.slots if s.target_id_type in {'OBJECT', 'UNSPECIFIED'}]
    return next((s for s in usable if s.name_display == obj.name), usable[0] if usable else None)


def active_slot(obj: bpy.types.ID):
    """The action slot ``obj`` is animated through, or None (no action, or before 4.4)."""
    anim = obj.animation_data
    if not SLOTTED_ACTIONS or anim is None or anim.action is None:
        return None
    return anim.action_slot


def _channelbag(action: bpy.types.Action, slot, *, create: bool):
    # One layer with one keyframe strip is what Blender itself makes when keying in the UI.
    if not action.layers:
        if not create:
            return None
        action.layers.new("Layer")
    layer = action.layers[0]
    if not layer.strips:
        if not create:
            return None
        layer.strips.new(type='KEYFRAME')
    return layer.strips[0].channelbag(slot, ensure=create)


def action_fcurves(action: bpy.types.Action, slot=None) -> list:
    """The F-curves of ``action`` for ``slot`` (4.4+) or of the whole action (before 4.4)."""
    if not SLOTTED_ACTIONS:
        return list(action.fcurves)
    if slot is None:
        return []
    bag = _channelbag(action, slot, create=False)
    return list(bag.fcurves) if bag is not None else []


def new_fcurve(action: bpy.types.Action, slot, data_path: str, index: int, group: str):
    """A new F-curve ``data_path[index]`` in ``action`` (the channelbag of ``slot`` on 4.4+),
    in the F-curve group ``group`` (created on first use), like Blender's own keying does."""
    if not SLOTTED_ACTIONS:
        return action.fcurves.new(data_path, index=index, action_group=group)
    bag = _channelbag(action, slot, create=True)
    fcurve = bag.fcurves.new(data_path, index=index)
    fcurve.group = bag.groups.get(group) or bag.groups.new(group)
    return fcurve


def push_action_to_nla(obj: bpy.types.ID, *, track_name: str | None = None):
    """Move ``obj``'s active action into a new NLA track (as Blender's "Push Down" does).

    The strip starts at the action's first frame and keeps the slot (4.4+). Returns the new
    NLA track, or None if ``obj`` has no active action. The active action is cleared.
    """
    anim = obj.animation_data
    if anim is None or anim.action is None:
        return None
    action = anim.action
    slot = active_slot(obj)
    track = anim.nla_tracks.new()
    track.name = track_name or action.name
    start = int(round(action.frame_range[0]))
    strip = track.strips.new(action.name, start, action)
    if slot is not None and strip.action_slot != slot:
        strip.action_slot = slot
    anim.action = None
    return track


# ---------------------------------------------------------------------------------------------
# Files

def save_copy(filepath: str) -> None:
    """Save the open file as a copy at ``filepath`` (it keeps its own name), without
    evaluating the scene first.

    ``bpy.ops`` updates the view layer before and after every operator. After a long
    generation that evaluation copies the new Action into the evaluated scene: about 60 bytes
    a key, 2.7 GB for 3 h of motion (46.6 million keys), which the file does not need (it
    stores the original data). The operator is therefore called through the function the
    ``bpy.ops`` wrapper itself calls (``_bpy.ops.call``: the same in 4.2, 4.5 and 5.0);
    a Blender without it gets the wrapper. Raises RuntimeError as ``bpy.ops`` does."""
    op = bpy.ops.wm.save_as_mainfile
    try:
        from _bpy import ops as _ops
        call = _ops.call
    except (ImportError, AttributeError):  # pragma: no cover - every supported version has it
        op(filepath=filepath, copy=True)
        return
    call(op.idname_py(), {"filepath": filepath, "copy": True})


# ---------------------------------------------------------------------------------------------
# Rendering

def eevee_engine_id() -> str:
    """The render engine id of EEVEE on this Blender (``scene.render.engine = ...``)."""
    items = bpy.types.RenderSettings.bl_rna.properties["engine"].enum_items
    return "BLENDER_EEVEE_NEXT" if "BLENDER_EEVEE_NEXT" in items.keys() else "BLENDER_EEVEE"


def set_ffmpeg_output(scene: bpy.types.Scene, *, container: str = 'MPEG4', codec: str = 'H264',
                      audio_codec: str = 'AAC', audio_channels: str = 'STEREO') -> None:
    """Set the scene's render output to an FFmpeg video (default: MP4, H.264 + AAC)."""
    image_settings = scene.render.image_settings
    if hasattr(image_settings, "media_type"):  # 5.0: the media type gates the file formats
        image_settings.media_type = 'VIDEO'
    image_settings.file_format = 'FFMPEG'
    ffmpeg = scene.render.ffmpeg
    ffmpeg.format = container
    ffmpeg.codec = codec
    ffmpeg.audio_codec = audio_codec
    ffmpeg.audio_channels = audio_channels


#: The Anti-Aliasing node's edge threshold and contrast limit, the same on every version: the
#: defaults differ (4.2: 1.0 and 0.2, which leave most edges jagged; 5.0: 0.2 and 2.0). 0.1
#: finds more of the character's edges for the same cost (SSIM against 8 samples, glTF robot
#: preview: 0.9918 at 4.2's default, 0.9931 at 0.2, 0.9942 at 0.1).
SMAA_THRESHOLD = 0.1
SMAA_CONTRAST_LIMIT = 2.0


def antialias_compositor(scene: bpy.types.Scene):
    """Make ``scene``'s compositor run Blender's Anti-Aliasing node (SMAA, on the CPU) on its
    render, replacing whatever compositing it had. Returns the node group made for it on
    5.0 (``scene.compositing_node_group``, an ID of its own the caller removes afterwards),
    None before (4.2-4.5 keep an embedded ``scene.node_tree``, which goes with the scene).

    ``scene`` must be a scene of its own (a ``Scene.copy()``), never the user's: on 4.2-4.5
    its node tree is edited in place."""
    if hasattr(scene, "compositing_node_group"):  # 5.0: compositing is a node group asset
        tree = bpy.data.node_groups.new("DDCCCAE anti-aliasing", "CompositorNodeTree")
        tree.interface.new_socket("Image", in_out="OUTPUT", socket_type="NodeSocketColor")
        out = tree.nodes.new("NodeGroupOutput")
        scene.compositing_node_group = tree
        made = tree
    else:
        scene.use_nodes = True
        tree = scene.node_tree
        for node in list(tree.nodes):
            tree.nodes.remove(node)
        out = tree.nodes.new("CompositorNodeComposite")
        made = None
    layers = tree.nodes.new("CompositorNodeRLayers")
    layers.scene = scene
    aa = tree.nodes.new("CompositorNodeAntiAliasing")
    if hasattr(aa, "threshold"):  # 4.2-4.5: node properties
        aa.threshold, aa.contrast_limit = SMAA_THRESHOLD, SMAA_CONTRAST_LIMIT
    else:  # 5.0: node inputs
        aa.inputs["Threshold"].default_value = SMAA_THRESHOLD
        aa.inputs["Contrast Limit"].default_value = SMAA_CONTRAST_LIMIT
    tree.links.new(layers.outputs["Image"], aa.inputs["Image"])
    tree.links.new(aa.outputs["Image"], out.inputs[0])
    scene.render.use_compositing = True
    return made
