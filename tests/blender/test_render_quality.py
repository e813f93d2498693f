"""Render quality (``quality=`` of Render Preview, ``--quality`` of batch.py generate, a study
plan's ``[render] quality``): each name reaches Blender's render settings, the fast default
looks like the 8-sample render earlier versions made (SSIM), and nothing made for it stays."""

import json
import subprocess

import bpy
import pytest

from ddcccae_core import study as stimuli
from tests.support import FIXTURES, GENEA2020_FBX, batch

ROBOT = FIXTURES / "rigs" / "RobotExpressive.glb"
SPEECH = FIXTURES / "speech" / "arctic_a0007.wav"


class SettingsSpy:
    """The anti-aliasing of the scene being rendered, read by a ``render_pre`` handler:
    ``scene.display.render_aa`` and the node types its compositor runs (None: no compositing)."""

    def __init__(self):
        self.seen = []

        @bpy.app.handlers.persistent  # a stimulus job loads an empty file first
        def pre(scene, *_):
            self._pre(scene)

        self.handler = pre

    def __enter__(self):
        bpy.app.handlers.render_pre.append(self.handler)
        return self

    def __exit__(self, *exc):
        bpy.app.handlers.render_pre.remove(self.handler)

    def _pre(self, scene):
        nodes = None
        if hasattr(scene, "compositing_node_group"):  # 5.0
            if scene.compositing_node_group is not None:
                nodes = sorted(n.bl_idname for n in scene.compositing_node_group.nodes)
        elif scene.use_nodes and scene.node_tree is not None:  # 4.2-4.5
            nodes = sorted(n.bl_idname for n in scene.node_tree.nodes)
        self.seen.append((scene.display.render_aa, nodes if scene.render.use_compositing else None))


def _ssim(a, b) -> float:
    """ffmpeg's SSIM (All, 0..1) of two videos of the same size, frame by frame."""
    done = subprocess.run(["ffmpeg", "-v", "info", "-nostdin", "-i", str(a), "-i", str(b),
                           "-lavfi", "[0:v][1:v]ssim", "-f", "null", "-"], capture_output=True, text=True)
    return float(done.stderr.rsplit("All:", 1)[1].split()[0])


def _compositing(scene):
    """What of ``scene``'s compositing a render could change."""
    tree = (scene.compositing_node_group if hasattr(scene, "compositing_node_group")
            else scene.node_tree if scene.use_nodes else None)
    return scene.display.render_aa, scene.render.use_compositing, tree and len(tree.nodes)


def _import(path):
    before = set(bpy.data.objects)
    if path.suffix == ".fbx":
        bpy.ops.import_scene.fbx(filepath=str(path))
    else:
        bpy.ops.import_scene.gltf(filepath=str(path))
    arm = next(o for o in bpy.data.objects if o not in before and o.type == "ARMATURE")
    bpy.context.view_layer.objects.active = arm
    return arm


@pytest.mark.parametrize("rig", [GENEA2020_FBX, ROBOT], ids=["genea2020-fbx", "robot-glb"])
def test_each_quality_reaches_the_render_and_standard_looks_like_eight_samples(extension, rig, tmp_path):
    render = extension.module("addon.render")
    arm = _import(rig)
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, 6
    groups, scenes, before = len(bpy.data.node_groups), len(bpy.data.scenes), _compositing(scene)
    videos = {}
    for quality in ("high", "standard", "draft", "16"):
        with SettingsSpy() as spy:
            videos[quality] = render.render_preview(bpy.context, tmp_path / f"{quality}.mp4", armature=arm,
                                                    audio=False, quality=quality, report=lambda *_: None)
        render_aa, nodes = spy.seen[0]
        assert render_aa == {"high": "8", "standard": "OFF", "draft": "OFF", "16": "16"}[quality]
        if quality == "standard":  # SMAA on the CPU after a render without samples
            assert nodes is not None and "CompositorNodeAntiAliasing" in nodes
        else:
            assert nodes is None or "CompositorNodeAntiAliasing" not in nodes
    # Nothing made for a render stays, and the user's scene keeps Blender's defaults.
    assert (len(bpy.data.node_groups), len(bpy.data.scenes)) == (groups, scenes)
    assert _compositing(scene) == before
    # The picture: the new default and draft against the 8-sample render of earlier versions.
    assert _ssim(videos["standard"], videos["high"]) >= 0.99
    assert _ssim(videos["draft"], videos["high"]) >= 0.98  # readable, with jagged edges


def test_unknown_quality_is_refused_before_rendering(extension, genea2020_rig, tmp_path):
    render = extension.module("addon.render")
    for bad in ("ultra", "12", "", None, 8.5):
        with pytest.raises(render.RenderError, match="quality must be draft, standard, high or a sample count"):
            render.render_preview(bpy.context, tmp_path / "x.mp4", armature=genea2020_rig, quality=bad)
    assert not (tmp_path / "x.mp4").exists()


def test_a_stimulus_job_renders_with_the_quality_its_study_records(extension, tmp_path):
    plan = tmp_path / "plan.toml"
    plan.write_text(f"""
[study]
name = "q"
seed = 3
with_audio = false
[render]
character = "{GENEA2020_FBX}"
resolution = [160, 90]
fps = 20
lead_in_s = 0.0
quality = "draft"
[attention]
per_participant = 0
[[segments]]
audio = "{FIXTURES}/beat_scott/2_scott_0_1_1.wav"
bvh = "{FIXTURES}/beat_scott/2_scott_0_1_1.bvh"
start_s = 12.0
end_s = 12.5
[[conditions]]
name = "N"
kind = "natural"
""")
    out = tmp_path / "study"
    stimuli.write_study(plan, out, report=lambda *_: None)
    job = json.loads((out / "jobs.json").read_text())["jobs"][0]
    assert job["render"]["quality"] == "draft"
    with SettingsSpy() as spy:
        extension.module("addon.stimuli_render").render_job(job, out, report=lambda *_: None)
    assert spy.seen[0] == ("OFF", None)
    assert (out / job["output"]).is_file()


def test_batch_generate_shows_a_few_progress_lines_and_logs_blenders_messages(tmp_path):
    """``--quality draft --preview`` as a user runs it: the quality reaches the preview, the
    output is one line per stage, and Blender's own messages are in <out>.log, which it names."""
    done = batch("generate", "--audio", SPEECH, "--rig", GENEA2020_FBX, "--out", tmp_path / "o.blend",
                 "--preview", tmp_path / "o.mp4", "--resolution", "320x180", "--quality", "draft", timeout=600)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    lines = done.stdout.splitlines()
    assert len(lines) <= 10 and not done.stderr.strip(), done.stdout + done.stderr
    for noise in ("append frame", "user property type", "egl error"):  # 4.2: "Append frame N"
        assert noise not in (done.stdout + done.stderr).lower()
    assert any(ln.startswith("rendering 320x180 draft: done in") for ln in lines), done.stdout
    assert f"Blender's messages: {tmp_path / 'o.log'}" in lines
    log = (tmp_path / "o.log").read_text()
    assert "append frame" in log.lower() and "User property type" in log
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o.blend", "o.log", "o.mp4"]


def test_render_preview_button_renders_at_the_panels_quality(extension, genea2020_rig, tmp_path):
    """The panel's Quality reaches the render the Render Preview button makes; default standard."""
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, 3
    assert scene.ddcccae.render_quality == "standard"
    seen = []
    for quality in ("draft", "high"):
        scene.ddcccae.render_quality = quality
        with SettingsSpy() as spy:
            assert bpy.ops.ddcccae.render_preview(filepath=str(tmp_path / f"{quality}.mp4"),
                                                  resolution_x=160, resolution_y=90) == {"FINISHED"}
        seen.append(spy.seen[0][0])
    assert seen == ["OFF", "8"]
