# SPDX-License-Identifier: GPL-3.0-or-later
"""The extension's per-scene settings: one property group at ``Scene.ddcccae``.

Everything the Gestures panel shows and the Generate operator reads lives in
:class:`DDCCCAE_PG_settings`, the Scene panel's rows too (``scene_pairs``, each a
:class:`DDCCCAE_PG_scene_pair`: sound strip -> armature and the options the row sets
itself); ``unregister`` removes the pointer, so disabling the extension leaves no RNA
properties behind (values stored in .blend files stay as ID properties and come back when
the extension is enabled again).
"""

import bpy

from .. import compat, library_files


def _is_armature(_settings, obj) -> bool:
    return obj.type == 'ARMATURE'


# Blender keeps only pointers to the strings of dynamic enum items: hold them here.
_library_items_cache: list[tuple] = []
_BUNDLED = 0


def library_items(_settings, _context):
    """Bundled library (0), then the user's libraries (1, 2, ...), then a stored name whose
    file is gone (so the panel shows it instead of silently falling back)."""
    items = [("BUNDLED", "Bundled (BEAT)", "The library shipped with the model: one BEAT "
              "speaker's captured motion and its mirror (CC BY-NC 4.0)", 'PACKAGE', _BUNDLED)]
    for i, entry in enumerate(library_files.user_libraries(), 1):
        items.append((entry.name, entry.name, f"Your library {entry.path}", 'FILE', i))
    name = getattr(_settings, "library", "") if _settings is not None else ""
    if name and name not in {it[0] for it in items}:
        items.append((name, f"{name} (missing)", "No such library in your library folder", 'ERROR', len(items)))
    _library_items_cache[:] = items
    return _library_items_cache


def _get_library_choice(self) -> int:
    for ident, _n, _d, _i, number in library_items(self, None):
        if ident == (self.library or "BUNDLED"):
            return number
    return _BUNDLED


def _set_library_choice(self, value: int) -> None:
    for ident, _n, _d, _i, number in library_items(self, None):
        if number == value:
            self.library = "" if number == _BUNDLED else ident
            return


STYLE_ITEMS = (
    ('MATCHED', "Matched", "The model's output rendered from captured motion of a library "
                           "(motion matching): moves like real capture"),
    ('MODEL', "Model Only", "The D-DCCCAE model's output as it is (the paper's method)"),
)

#: What a scene row can set for itself (else the scene's settings apply): row toggle ->
#: the settings' properties it copies when switched on.
PAIR_OVERRIDES = {
    "use_style": ("style",),
    "use_library": ("library", "library_file"),
    "use_variety": ("variety",),
    "use_amplitude": ("amplitude",),
    "use_seed": ("seed",),
}


def _override_toggled(name):
    def update(pair, _context):
        # Switching a row's own value on starts it from the scene's, so nothing jumps.
        if getattr(pair, name):
            props = settings(pair.id_data)
            for prop in PAIR_OVERRIDES[name]:
                setattr(pair, prop, getattr(props, prop))
    return update


class DDCCCAE_PG_scene_pair(bpy.types.PropertyGroup):
    """One character of a scene (Gestures > Scene): a sound strip, the armature it drives,
    and the options this row sets for itself (the others come from the scene's settings)."""

    sound_strip: bpy.props.StringProperty(
        name="Sound Strip", description="Sound strip whose speech this character speaks")
    armature: bpy.props.PointerProperty(
        name="Armature", type=bpy.types.Object, poll=_is_armature,
        description="The character's armature (one row per armature)")
    use_style: bpy.props.BoolProperty(
        name="Own Style", update=_override_toggled("use_style"),
        description="Use this row's style instead of the scene's")
    style: bpy.props.EnumProperty(name="Style", description="How this character's gestures are made",
                                  items=STYLE_ITEMS, default='MATCHED')
    use_library: bpy.props.BoolProperty(
        name="Own Library", update=_override_toggled("use_library"),
        description="Use this row's motion library instead of the scene's")
    library: bpy.props.StringProperty(name="Library Name", options={'HIDDEN'})
    library_choice: bpy.props.EnumProperty(
        name="Library", description="Motion library this character's Matched style draws from",
        items=library_items, get=_get_library_choice, set=_set_library_choice)
    library_file: bpy.props.StringProperty(
        name="Library File", subtype='FILE_PATH', options=compat.BLEND_RELATIVE_PATH_OPTIONS,
        description="A library .npz to use instead of the one chosen above (empty: the choice above)")
    use_variety: bpy.props.BoolProperty(
        name="Own Variety", update=_override_toggled("use_variety"),
        description="Use this row's variety instead of the scene's")
    variety: bpy.props.FloatProperty(
        name="Variety", subtype='FACTOR', default=0.5, min=0.0, max=1.0,
        description="0: long continuous stretches of captured motion, 1: frequent cuts")
    use_amplitude: bpy.props.BoolProperty(
        name="Own Amplitude", update=_override_toggled("use_amplitude"),
        description="Use this row's amplitude instead of the scene's")
    amplitude: bpy.props.FloatProperty(
        name="Amplitude", description="Scale of this character's motion around the mean pose",
        default=1.0, min=0.0, soft_max=2.0)
    use_seed: bpy.props.BoolProperty(
        name="Own Seed", update=_override_toggled("use_seed"),
        description="Use this row's seed instead of the scene's")
    seed: bpy.props.IntProperty(
        name="Seed", default=0, min=0,
        description="Seed of this character's library search; characters sharing a library "
                    "add their order among them, so no two play the same capture in sync")


class DDCCCAE_PG_settings(bpy.types.PropertyGroup):
    """Settings of the Generate Gestures tool for this scene."""

    sound_strip: bpy.props.StringProperty(
        name="Sound Strip",
        description="Sound strip of the Video Sequencer whose speech drives the gestures "
                    "(empty: the active strip, if it is a sound strip)",
    )
    armature: bpy.props.PointerProperty(
        name="Armature", type=bpy.types.Object, poll=_is_armature,
        description="Rig to animate (empty: the active object, if it is an armature)",
    )
    keep_previous: bpy.props.EnumProperty(
        name="Previous Action",
        description="What happens to the armature's current action when new keys are written",
        items=(
            ('NLA', "Push to NLA", "Move the previous action into a new NLA track"),
            ('FAKE_USER', "Keep (Fake User)", "Unassign the previous action and keep it with a fake user"),
        ),
        default='NLA',
    )
    amplitude: bpy.props.FloatProperty(
        name="Amplitude", description="Scale of the motion around the model's mean pose",
        default=1.0, min=0.0, soft_max=2.0,
    )
    smoothing: bpy.props.BoolProperty(
        name="Smoothing", description="Run the model's post-filter autoencoder over the motion",
        default=True,
    )
    use_start_frame: bpy.props.BoolProperty(
        name="Override Start Frame",
        description="Start the keys at the frame below instead of the strip's start frame",
        default=False,
    )
    start_frame: bpy.props.IntProperty(
        name="Start Frame", description="First keyed frame when overriding the strip's start",
        default=1,
    )
    bones: bpy.props.EnumProperty(
        name="Bones", description="Which mapped bones receive keys",
        items=(
            ('ALL', "All Mapped", "Every upper-body bone of the bone map"),
            ('ARMS', "Arms Only", "Shoulders, arms, hands and fingers"),
            ('NO_HEAD', "No Head", "Every mapped bone except the neck and head"),
        ),
        default='ALL',
    )
    seed: bpy.props.IntProperty(
        name="Seed", description="Seed of the library search (the same seed gives the same motion) "
                                 "and of any stochastic part of the model",
        default=0, min=0,
    )
    style: bpy.props.EnumProperty(
        name="Style", description="How the gestures are made", items=STYLE_ITEMS, default='MATCHED',
    )
    library: bpy.props.StringProperty(
        name="Library Name", options={'HIDDEN'},
        description="The library Matched draws from: empty for the bundled one, else the name "
                    "of one of your libraries (Gestures > Motion Library)",
    )
    library_choice: bpy.props.EnumProperty(
        name="Library", description="Motion library the Matched style draws its motion from",
        items=library_items, get=_get_library_choice, set=_set_library_choice,
    )
    library_file: bpy.props.StringProperty(
        name="Library File", subtype='FILE_PATH', options=compat.BLEND_RELATIVE_PATH_OPTIONS,
        description="A library .npz to use instead of the one chosen above (empty: the choice above)",
    )
    library_new_name: bpy.props.StringProperty(
        name="Name", default="My motion",
        description="Name of the next library built in Gestures > Motion Library (its file name)",
    )
    library_mirror: bpy.props.BoolProperty(
        name="Mirror", default=True,
        description="Also add every clip of a new library mirrored left to right (twice the motion)",
    )
    variety: bpy.props.FloatProperty(
        name="Variety", subtype='FACTOR', default=0.5, min=0.0, max=1.0,
        description="0: long continuous stretches of captured motion, 1: frequent cuts",
    )
    keep_poses: bpy.props.BoolProperty(
        name="Keep Keyed Poses", default=True,
        description="The motion passes through the poses keyed in the armature's action (any key "
                    "that is not of the type Generated on a mapped bone); off: they are replaced",
    )
    rest_in_pauses: bpy.props.BoolProperty(
        name="Rest in Pauses", default=True,
        description="Come to rest (the library's idle motion) while nobody speaks; "
                    "shorter pauses flow on",
    )
    pause_seconds: bpy.props.FloatProperty(
        name="Pause", default=0.7, min=0.3, max=10.0, unit='TIME_ABSOLUTE', precision=2,
        description="The shortest pause (seconds) in which the hands settle to rest",
    )
    simplify: bpy.props.BoolProperty(
        name="Simplify", default=True,
        description="Write few Bezier keys at the extremes of the motion, easy to edit, instead of a key "
                    "on every frame; every frame stays within the tolerance of the dense motion",
    )
    simplify_tolerance: bpy.props.FloatProperty(
        name="Tolerance", default=1.0, min=0.0, max=45.0, soft_min=0.1, soft_max=5.0, precision=2,
        description="Simplify: the largest rotation (degrees) a keyed bone may differ from the dense "
                    "motion at any frame (0: a key every frame)",
    )
    scene_pairs: bpy.props.CollectionProperty(
        type=DDCCCAE_PG_scene_pair, name="Scene Pairs",
        description="The characters of the scene: sound strip -> armature (Gestures > Scene)",
    )
    scene_pair_index: bpy.props.IntProperty(name="Active Pair", default=0, min=0)
    scene_look_at_speaker: bpy.props.BoolProperty(
        name="Look at Speaker", default=False,
        description="Generate All: a listener's head turns towards whoever speaks (within 25 degrees, smoothly, "
                    "on top of its own motion)",
    )
    render_quality: bpy.props.EnumProperty(
        name="Quality", description="Anti-aliasing of Render Preview (docs/blender.md, \"Render quality\")",
        items=(
            ('draft', "Draft", "No anti-aliasing: the fastest readable picture, jagged edges"),
            ('standard', "Standard", "Smoothed edges (SMAA after the render), about 3x faster than High"),
            ('high', "High", "8 samples per pixel, Blender's default and the look of earlier versions"),
        ),
        default='standard',
    )


def settings(scene: bpy.types.Scene) -> DDCCCAE_PG_settings:
    """The extension's settings of ``scene`` (``scene.ddcccae``)."""
    return scene.ddcccae


def library_option(props) -> str:
    """The ``GenerateOptions.library`` value the settings choose: the file if one is given,
    else the chosen library's name ('' = bundled)."""
    return props.library_file or props.library


def register() -> None:
    bpy.utils.register_class(DDCCCAE_PG_scene_pair)
    bpy.utils.register_class(DDCCCAE_PG_settings)
    bpy.types.Scene.ddcccae = bpy.props.PointerProperty(type=DDCCCAE_PG_settings)


def unregister() -> None:
    del bpy.types.Scene.ddcccae
    bpy.utils.unregister_class(DDCCCAE_PG_settings)
    bpy.utils.unregister_class(DDCCCAE_PG_scene_pair)
