"""The Gestures panels' content (panels do not draw in background mode, so their draw
functions run against a recording layout)."""

import types

import bpy
import pytest


class Layout:
    """Records what a panel puts into its layout: a flat log of (kind, name) for the order, and
    a tree (:attr:`items`) for :func:`cut_texts` to place every text at its width."""

    def __init__(self, log, kind="column", factor=None, split_props=False, heading=""):
        self.log, self.kind, self.factor, self.heading = log, kind, factor, heading
        self.items = []  # Layout children and (kind, data, name, text, icon) entries
        self.use_property_split = split_props
        self.use_property_decorate = False
        self.active = self.enabled = True
        self.scale_y = 1.0

    def _child(self, kind, factor=None, heading="", **k):
        child = Layout(self.log, kind, factor, self.use_property_split, heading)
        self.items.append(child)
        return child

    def row(self, *, heading="", **k):
        return self._child("row", heading=heading)

    def column(self, *, heading="", **k):
        return self._child("column", heading=heading)

    def box(self, **k):
        return self._child("column")

    def split(self, *, factor=0.5, **k):
        return self._child("split", factor)

    def operator(self, idname, text=None, icon='NONE', **k):
        self.log.append(("operator", idname))
        self.items.append(("operator", None, idname, text, icon))
        return types.SimpleNamespace()  # operator properties the panel sets

    def prop(self, data, name, text=None, icon='NONE', **k):
        self.log.append(("prop", name))
        self.items.append(("prop", data, name, text, icon))

    def prop_search(self, data, name, *a, text=None, icon='NONE', **k):
        self.log.append(("prop", name))
        self.items.append(("prop", data, name, text, icon))

    def label(self, text="", icon='NONE', **k):
        self.log.append(("label", text))
        self.items.append(("label", None, None, text, icon))

    def template_list(self, listtype, list_id, data, propname, *a, **k):
        self.log.append(("list", listtype))

    def separator(self, **k):
        pass


#: The sidebar at its default width and UI scale 1.0 (Blender's UI_SIDEBAR_PANEL_WIDTH,
#: 220 px), less the category tabs (20 px) and the panel's margins (2 x 10 px): 180 px of
#: layout. The real window (the gui tier's OCR) is the final word; this check runs on every
#: wheel and fails when a text outgrows the room the layout gives it.
CONTENT_PX = 180
#: Property split: the label column is 40 % of the row (Blender's UI_ITEM_PROP_SEP_DIVIDE).
SPLIT = 0.4
#: A button's or label's text margins (both sides) and an icon's width, px at UI scale 1.0.
TEXT_MARGIN_PX, ICON_PX = 12, 20
#: Blender's UI font size (11 pt at 72 dpi: 11 px at UI scale 1.0).
FONT_PX = 11


def _texts(node, width, out, split_props=None):
    """(text, width it has, what) of every text ``node`` draws, placed as Blender's layout
    does: a row shares its width equally, a split by its factor, a column gives each child all."""
    split_props = node.use_property_split if split_props is None else split_props
    if node.heading:
        out.append((node.heading, SPLIT * width - TEXT_MARGIN_PX, "heading"))
        if split_props:  # the heading takes the label column; the items share the rest
            width, split_props = (1 - SPLIT) * width, False
    n = len(node.items)
    # In a row, a checkbox or a button without text is one icon wide; the others share the rest.
    small = [not isinstance(it, Layout) and it[3] == "" and it[0] in ("prop", "operator")
             and (it[0] == "operator" or it[1].bl_rna.properties[it[2]].type == 'BOOLEAN')
             for it in node.items]
    icon_w = ICON_PX + 4
    for i, item in enumerate(node.items):
        if node.kind == "row":
            w = icon_w if small[i] else (width - icon_w * sum(small)) / max(n - sum(small), 1)
        elif node.kind == "split":
            w = width * node.factor if i == 0 else width * (1 - node.factor) / max(n - 1, 1)
        else:
            w = width
        if isinstance(item, Layout):
            _texts(item, w, out, False if node.heading and node.use_property_split else None)
            continue
        kind, data, name, text, icon = item
        icon_px = ICON_PX if icon != 'NONE' else 0
        if kind == "operator":
            op = getattr(bpy.ops, name.split(".")[0])
            label = text if text is not None else getattr(op, name.split(".")[1]).get_rna_type().name
            out.append((label, w - TEXT_MARGIN_PX - icon_px, f"button {name}"))
        elif kind == "label":
            out.append((text, w - TEXT_MARGIN_PX - icon_px, "label"))
        else:
            rna = data.bl_rna.properties[name]
            label = rna.name if text is None else text
            if rna.type == 'BOOLEAN':  # the text sits beside the checkbox, right of the split
                room = (1 - SPLIT) * w if split_props else w
                out.append((label, room - TEXT_MARGIN_PX - ICON_PX, f"checkbox {name}"))
                continue
            if label and split_props:
                out.append((label, SPLIT * w - TEXT_MARGIN_PX, f"label of {name}"))
            if rna.type == 'ENUM':
                value = getattr(data, name)
                shown = next(it.name for it in rna.enum_items_static_ui or rna.enum_items
                             if it.identifier == value) if rna.enum_items else value
                room = (1 - SPLIT) * w if split_props else w
                out.append((shown, room - TEXT_MARGIN_PX - ICON_PX, f"value of {name}"))  # and its arrow


def cut_texts(panel_cls) -> list[str]:
    """Every text of the panel that Blender would cut at the default sidebar width: measured
    with Blender's own font (blf) at UI scale 1.0 against the room the layout gives it."""
    import blf

    root = Layout([])
    panel_cls.draw(type("P", (), {"layout": root})(), bpy.context)
    placed = []
    _texts(root, CONTENT_PX, placed)
    blf.size(0, FONT_PX)
    return [f"{what}: {text!r} needs {blf.dimensions(0, text)[0]:.0f} px, has {room:.0f}"
            for text, room, what in placed if text and blf.dimensions(0, text)[0] > room]


@pytest.fixture
def panels(extension):
    return extension.module("addon.ui.panels")


def _draw(panel_cls):
    log = []
    fake = type("P", (), {"layout": Layout(log)})()
    panel_cls.draw(fake, bpy.context)
    return log


SIDEBARS = ("view3d", "sequencer")
#: The sub-panels of the Gestures panel in the order they show, and what each holds.
SUB_PANELS = {
    "style": {"style", "library_choice", "library_file", "variety", "amplitude", "smoothing", "seed"},
    "timing": {"rest_in_pauses", "pause_seconds", "use_start_frame", "start_frame"},
    "keys": {"bones", "simplify", "simplify_tolerance", "keep_poses", "keep_previous"},
    "output": {"render_quality"},
    "bonemap": set(),
}


@pytest.mark.parametrize("sidebar", SIDEBARS)
def test_panel_shows_its_target_then_generate_first_and_the_options_in_closed_sub_panels(
        panels, sidebar, genea2020_rig):
    main = getattr(panels, f"DDCCCAE_PT_gestures_{sidebar}")
    log = _draw(main)
    # What it acts on, then the button the user came for, first and large; nothing else.
    assert [x for k, x in log if k == "prop"] == ["sound_strip", "armature"]
    assert [x for k, x in log if k == "operator"] == [
        "ddcccae.generate_gestures", "ddcccae.regenerate_range", "ddcccae.key_pose"]
    assert ("label", "Map: 45/45 joints") in log
    root = Layout([])
    main.draw(type("P", (), {"layout": root})(), bpy.context)
    big = [n for n in root.items if isinstance(n, Layout) for m in n.items if isinstance(m, Layout)
           and m.scale_y >= 1.5 and m.items[0][2] == "ddcccae.generate_gestures"]
    assert big, "Generate Gestures is not on a large row of its own"

    # Every option is in a sub-panel, closed at first, of this sidebar's Gestures panel.
    drawn = set()
    for name, holds in SUB_PANELS.items():
        sub = getattr(panels, f"DDCCCAE_PT_{name}_{sidebar}")
        assert sub.bl_parent_id == main.__name__ and sub.bl_space_type == main.bl_space_type
        assert sub.bl_category == "Gestures" and 'DEFAULT_CLOSED' in sub.bl_options
        props = {x for k, x in _draw(sub) if k == "prop"}
        assert holds == props, name
        drawn |= props
    assert len(drawn - {"use_start_frame", "simplify_tolerance"}) == 15  # the 15 option rows, none lost
    output = [x for k, x in _draw(getattr(panels, f"DDCCCAE_PT_output_{sidebar}")) if k == "operator"]
    assert output == ["ddcccae.export_bvh", "ddcccae.render_preview"]
    labels = [x for k, x in _draw(getattr(panels, f"DDCCCAE_PT_style_{sidebar}")) if k == "label"]
    assert " ".join(labels) == "Model: bundled D-DCCCAE (BEAT, CC BY-NC 4.0)"
    bone_map = [x for k, x in _draw(getattr(panels, f"DDCCCAE_PT_bonemap_{sidebar}")) if k == "label"]
    assert bone_map[:2] == ["Trinity / GENEA 2020", "45/45 joints mapped"]


def test_both_sidebars_draw_the_same_panels_from_one_definition(panels, genea2020_rig):
    names = [f"gestures"] + list(SUB_PANELS)
    for name in names:
        view3d, sequencer = (getattr(panels, f"DDCCCAE_PT_{name}_{s}") for s in SIDEBARS)
        assert (view3d.bl_space_type, sequencer.bl_space_type) == ('VIEW_3D', 'SEQUENCE_EDITOR')
        assert view3d.bl_label == sequencer.bl_label
        assert _draw(view3d) == _draw(sequencer)
        assert hasattr(bpy.types, view3d.__name__) and hasattr(bpy.types, sequencer.__name__)


@pytest.mark.parametrize("name", ["gestures"] + list(SUB_PANELS))
def test_no_text_of_the_panel_is_cut_at_the_default_sidebar_width(panels, name, genea2020_rig):
    strip = bpy.context.scene.sequence_editor_create()
    assert cut_texts(getattr(panels, f"DDCCCAE_PT_{name}_view3d")) == []


def test_the_width_check_finds_a_cut_label(panels, genea2020_rig):
    # The layout before this panel: two buttons of one row and a long bone map line.
    class Old:
        def draw(self, context):
            row = self.layout.row(align=True)
            row.operator("ddcccae.generate_gestures", icon='ARMATURE_DATA')
            row.operator("ddcccae.regenerate_range", icon='FILE_REFRESH')
            self.layout.label(text=panels.bone_map_summary(genea2020_rig), icon='GROUP_BONE')
    cut = cut_texts(Old)
    assert [c.split(":")[0] for c in cut] == ["button ddcccae.generate_gestures",
                                              "button ddcccae.regenerate_range", "label"]


def test_panel_reports_a_rig_no_preset_maps(panels):
    data = bpy.data.armatures.new("odd")
    arm = bpy.data.objects.new("odd", data)
    bpy.context.scene.collection.objects.link(arm)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    b = data.edit_bones.new("thing")
    b.head, b.tail = (0, 0, 0), (0, 0, 1)
    bpy.ops.object.mode_set(mode="OBJECT")
    assert ("label", "No bone map") in _draw(panels.DDCCCAE_PT_gestures_view3d)
    why = " ".join(x for k, x in _draw(panels.DDCCCAE_PT_bonemap_view3d) if k == "label")
    assert "no" in why.lower() and "bone" in why.lower()
    assert cut_texts(panels.DDCCCAE_PT_bonemap_view3d) == []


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
    shown = "".join(t for k, t in log if k == "label")
    assert "".join(f"Folder: {folder}".split()) in "".join(shown.split())  # wrapped to the sidebar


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
    labels = "".join(x for k, x in log if k == "label")
    assert "".join("Bone map: Trinity / GENEA 2020, 45/45 joints (unmapped: none)".split()) in "".join(labels.split())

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


@pytest.mark.parametrize("module, panel", [("addon.ui.library_ui", "DDCCCAE_PT_library_view3d"),
                                           ("addon.ui.scene_ui", "DDCCCAE_PT_scene_view3d")])
def test_the_library_and_scene_panels_cut_no_text(extension, module, panel, genea2020_rig):
    props = bpy.context.scene.ddcccae
    row = props.scene_pairs.add()
    row.sound_strip, row.armature = "anna.wav", genea2020_rig
    cut = cut_texts(getattr(extension.module(module), panel))
    print("\n".join(cut))
    assert cut == []
