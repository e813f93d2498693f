"""The Gestures panels' content (panels do not draw in background mode, so their draw
functions run against a recording layout)."""

import types

import bpy
import pytest


class Layout:
    """Records what a panel puts into its layout."""

    def __init__(self, log):
        self.log = log
        self.use_property_split = self.use_property_decorate = False
        self.active = True
        self.scale_y = 1.0

    def _child(self, *a, **k):
        return Layout(self.log)

    row = column = box = split = _child

    def operator(self, idname, **k):
        self.log.append(("operator", idname))
        return types.SimpleNamespace()  # operator properties the panel sets

    def prop(self, data, name, **k):
        self.log.append(("prop", name))

    def prop_search(self, data, name, *a, **k):
        self.log.append(("prop", name))

    def label(self, text="", **k):
        self.log.append(("label", text))

    def template_list(self, listtype, list_id, data, propname, *a, **k):
        self.log.append(("list", listtype))

    def separator(self, **k):
        pass


@pytest.fixture
def panels(extension):
    return extension.module("addon.ui.panels")


def _draw(panel_cls):
    log = []
    fake = type("P", (), {"layout": Layout(log)})()
    panel_cls.draw(fake, bpy.context)
    return log


@pytest.mark.parametrize("which", ["DDCCCAE_PT_gestures_view3d", "DDCCCAE_PT_gestures_sequencer"])
def test_panel_shows_settings_bone_map_model_and_buttons(panels, which, genea2020_rig):
    log = _draw(getattr(panels, which))
    ops = [x for k, x in log if k == "operator"]
    assert ops == ["ddcccae.generate_gestures", "ddcccae.export_bvh", "ddcccae.render_preview"]
    props = {x for k, x in log if k == "prop"}
    assert {"sound_strip", "armature", "bones", "amplitude", "smoothing", "keep_previous",
            "style", "library_choice", "library_file", "variety", "rest_in_pauses", "pause_seconds",
            "render_quality"} <= props
    labels = [x for k, x in log if k == "label"]
    assert "Bone map: Trinity / GENEA 2020, 45/45 joints (unmapped: none)" in labels
    assert any(t.startswith("Model: bundled") for t in labels)


def test_panel_reports_a_rig_no_preset_maps(panels):
    data = bpy.data.armatures.new("odd")
    arm = bpy.data.objects.new("odd", data)
    bpy.context.scene.collection.objects.link(arm)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    b = data.edit_bones.new("thing")
    b.head, b.tail = (0, 0, 0), (0, 0, 1)
    bpy.ops.object.mode_set(mode="OBJECT")
    labels = [x for k, x in _draw(panels.DDCCCAE_PT_gestures_view3d) if k == "label"]
    assert any(t.startswith("Bone map: ") and "no" in t.lower() for t in labels)


@pytest.mark.parametrize("which", ["DDCCCAE_PT_library_view3d", "DDCCCAE_PT_library_sequencer"])
def test_motion_library_panel_lists_libraries_and_builds(extension, which):
    ui = extension.module("addon.ui.library_ui")
    files = extension.module("addon.library_files")
    core = extension.module("ddcccae_core.matching.library")
    folder = files.user_library_dir(create=True)
    path = folder / "studio take.npz"
    path.write_bytes(core.BUNDLED_LIBRARY.read_bytes())
    try:
        panel = getattr(ui, which)
        assert panel.bl_parent_id.startswith("DDCCCAE_PT_gestures_") and panel.bl_category == "Gestures"
        log = _draw(panel)
    finally:
        path.unlink()
    ops = [x for k, x in log if k == "operator"]
    assert ops == ["ddcccae.library_use", "ddcccae.library_use", "ddcccae.library_remove",
                   "ddcccae.library_from_files", "ddcccae.library_from_actions"]
    assert {"library_new_name", "library_mirror"} <= {x for k, x in log if k == "prop"}
    assert any(t == f"Folder: {folder}" for k, t in log if k == "label")


@pytest.mark.parametrize("which", ["DDCCCAE_PT_scene_view3d", "DDCCCAE_PT_scene_sequencer"])
def test_scene_panel_lists_pairs_with_their_bone_maps_and_generates_all(extension, which, genea2020_rig):
    ui = extension.module("addon.ui.scene_ui")
    props = bpy.context.scene.ddcccae
    odd = bpy.data.objects.new("odd", bpy.data.armatures.new("odd"))  # no bones: no bone map
    bpy.context.scene.collection.objects.link(odd)
    for strip, arm in (("anna.wav", genea2020_rig), ("bob.wav", odd)):
        row = props.scene_pairs.add()
        row.sound_strip, row.armature = strip, arm
    props.scene_pair_index = 0
    panel = getattr(ui, which)
    assert panel.bl_parent_id.startswith("DDCCCAE_PT_gestures_") and panel.bl_category == "Gestures"
    log = _draw(panel)
    assert ("list", "DDCCCAE_UL_scene_pairs") in log
    ops = [x for k, x in log if k == "operator"]
    assert ops == ["ddcccae.scene_pair_add", "ddcccae.scene_pair_remove", "ddcccae.scene_fill",
                   "ddcccae.generate_scene"]
    props_drawn = [x for k, x in log if k == "prop"]
    # The active row: its strip and armature, and each option with its own-value toggle.
    assert {"sound_strip", "armature", "use_style", "style", "use_library", "library_choice",
            "library_file", "use_variety", "variety", "use_amplitude", "amplitude", "use_seed",
            "seed", "scene_look_at_speaker"} <= set(props_drawn)
    labels = [x for k, x in log if k == "label"]
    assert "Bone map: Trinity / GENEA 2020, 45/45 joints (unmapped: none)" in labels

    # Each row of the list shows its strip, its armature and the armature's bone map.
    rows = []
    for i, item in enumerate(props.scene_pairs):
        row_log = []
        ui.DDCCCAE_UL_scene_pairs.draw_item(None, bpy.context, Layout(row_log), props, item, 0, props,
                                            "scene_pair_index", i)
        rows.append(row_log)
    assert [x for k, x in rows[0] if k == "prop"] == ["sound_strip", "armature"]
    assert ("label", "Trinity / GENEA 2020, 45/45") in rows[0]
    assert ("label", "no bone map") in rows[1]
