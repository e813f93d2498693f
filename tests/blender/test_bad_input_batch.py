"""addon/batch.py refuses bad input with one line and destroys nothing; failed writes and
Ctrl-C leave the old outputs whole and nothing behind (no temporary files, no Blender
temporary folder in the system temp dir).

Every case runs the real script in its own process, as a user runs it, in a folder that
already holds outputs of an earlier run (``o.blend``, ``p.mp4``, ``o.bvh``) and with its own
system temp dir (``TMPDIR``), so that anything a run leaves behind shows.
"""

import contextlib
import os
import random
import resource
import struct
import signal
import subprocess
import sys
import time
from pathlib import Path

import bpy
import pytest

from tests.blender import hostile_files
from tests.slurm.plan import PLAN as SLURM_PLAN
from tests.support import BATCH, FIXTURES, GENEA2020_FBX, batch, study_plan

SPEECH = FIXTURES / "speech" / "arctic_a0007.wav"  # 4.0 s
OLD = {"o.blend": b"an earlier .blend", "p.mp4": b"an earlier preview", "o.bvh": b"an earlier BVH"}


@pytest.fixture
def folder(tmp_path):
    """A folder with earlier outputs, odd inputs and its own temp dir."""
    for name, data in OLD.items():
        (tmp_path / name).write_bytes(data)
    (tmp_path / "empty.wav").write_bytes(b"")
    (tmp_path / "speech.blend").write_bytes(SPEECH.read_bytes())  # speech under a .blend name
    (tmp_path / "a.txt").write_text("not a folder")
    (tmp_path / "dir.wav").mkdir()
    (tmp_path / "dir.fbx").mkdir()
    (tmp_path / "dir.blend").mkdir()
    (tmp_path / "dir.bvh").mkdir()
    (tmp_path / "dir.toml").mkdir()
    (tmp_path / "rig.bvh").write_bytes(b"HIERARCHY\n")
    (tmp_path / "garbage.fbx").write_bytes(b"this is not an FBX file\n" * 10)
    # The FBX magic, version 7400 and 3000 random bytes (Blender's importer took 8 GB on it),
    # the real character cut mid-way, an ASCII FBX, broken glTF/GLB, random bytes as a .blend
    (tmp_path / "hostile.fbx").write_bytes(b"Kaydara FBX Binary  \x00\x1a\x00" + struct.pack("<I", 7400)
                                           + random.Random(7).randbytes(3000))
    real = GENEA2020_FBX.read_bytes()
    (tmp_path / "cut.fbx").write_bytes(real[:len(real) // 2])
    (tmp_path / "ascii.fbx").write_text("; FBX 7.4.0 project file\nFBXHeaderExtension:  {\n")
    (tmp_path / "broken.gltf").write_text("{ not json")
    (tmp_path / "cut.glb").write_bytes((FIXTURES / "rigs" / "RobotExpressive.glb").read_bytes()[:9000])
    (tmp_path / "random.blend").write_bytes(random.Random(3).randbytes(4000))
    (tmp_path / "plan.toml").write_text("[study]\nname = 'x'\n")
    # Hostile files that pass those structure checks: what only Blender's importer finds out
    for name, data in HOSTILE_FILES.items():
        (tmp_path / name).write_bytes(data() if callable(data) else data)
    (tmp_path / "hostile_scene.toml").write_text(
        f"[[characters]]\nname = 'Host'\nrig = '{GENEA2020_FBX}'\naudio = '{SPEECH}'\n\n"
        f"[[characters]]\nname = 'Guest'\nrig = 'nested_props.fbx'\naudio = '{SPEECH}'\n")
    (tmp_path / "study.toml").write_text(SLURM_PLAN)  # a good plan: 8 jobs
    (tmp_path / "systmp").mkdir()
    return tmp_path


def _real_blend() -> bytes:
    """The character saved as an uncompressed .blend by this Blender (cached)."""
    if not hasattr(_real_blend, "data"):
        import tempfile

        bpy.ops.wm.read_homefile(use_empty=True)
        bpy.ops.import_scene.fbx(filepath=str(GENEA2020_FBX))
        with tempfile.TemporaryDirectory() as tmp:
            bpy.ops.wm.save_as_mainfile(filepath=f"{tmp}/real.blend", copy=True, compress=False)
            _real_blend.data = Path(f"{tmp}/real.blend").read_bytes()
        bpy.ops.wm.read_homefile(use_empty=True)
    return _real_blend.data


HOSTILE_FILES = {
    "nested_props.fbx": hostile_files.fbx_huge_property_count,
    "nested_array.fbx": hostile_files.fbx_huge_array,
    "nested_past_end.fbx": hostile_files.fbx_nested_past_the_end,
    "cut_mended.fbx": lambda: hostile_files.fbx_cut_and_mended(GENEA2020_FBX.read_bytes(), 0.1),
    "huge_accessor.gltf": hostile_files.gltf_huge_accessor,
    "huge_buffer.gltf": hostile_files.gltf_huge_buffer,
    "huge_block.blend": lambda: hostile_files.blend_block_claims_huge(_real_blend()),
}


def snapshot(folder: Path) -> dict:
    """Every file and folder under ``folder`` with its bytes (None for folders)."""
    return {str(p.relative_to(folder)): (None if p.is_dir() else p.read_bytes())
            for p in sorted(folder.rglob("*"))}


def run_batch(folder: Path, args, env_extra=None, **kwargs):
    env = dict(os.environ, TMPDIR=str(folder / "systmp"), **(env_extra or {}))
    env.pop("DDCCCAE_DEBUG", None)
    return batch(*args, cwd=folder, timeout=300, env=env, **kwargs)


#: A small parent that runs its arguments and prints the peak memory (kB) of the largest
#: process of that tree (RUSAGE_CHILDREN of the test's own process would include every
#: Blender this test session started).
PEAK_PROBE = ("import resource, subprocess, sys; r = subprocess.run(sys.argv[1:]); "
              "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss); sys.exit(r.returncode)")


def run_measured(folder: Path, args):
    """run_batch with its time (s) and the peak memory (kB) of its largest process."""
    env = dict(os.environ, TMPDIR=str(folder / "systmp"))
    env.pop("DDCCCAE_DEBUG", None)
    t0 = time.monotonic()
    done = subprocess.run([sys.executable, "-c", PEAK_PROBE, sys.executable, str(BATCH), *args], cwd=folder,
                          capture_output=True, text=True, timeout=300, env=env)
    took = time.monotonic() - t0
    lines = done.stdout.strip().splitlines()
    peak_kb = int(lines[-1])
    done.stdout = "\n".join(lines[:-1])
    return done, took, peak_kb


def assert_refused(done, folder: Path, before: dict, status: int, words: str):
    error_lines = [ln for ln in done.stderr.splitlines() if ln.startswith("error:")]
    assert done.returncode == status, done.stderr[-2000:]
    assert len(error_lines) == 1, done.stderr[-2000:]
    assert all(w.lower() in error_lines[0].lower() for w in words.split("|")), error_lines[0]
    assert "Traceback" not in done.stderr and "Traceback" not in done.stdout
    assert snapshot(folder) == before  # old outputs byte for byte, no temp files, no new folders
    assert not list((folder / "systmp").iterdir())  # Blender's temp folder went with the run



def gen(*extra, audio=str(SPEECH), rig=str(GENEA2020_FBX), out="o.blend"):
    return ["generate", "--audio", audio, "--rig", rig, "--out", out, *extra]


# (arguments, words the error line must contain, separated by |). All of them fail before
# bpy is imported (about 0.3 s each) unless marked in BPY_CASES.
CASES = {
    "no command": ([], "required|command"),
    "unknown command": (["render"], "invalid choice"),
    "generate without options": (["generate"], "required|--audio"),
    "fps zero": (gen("--fps", "0"), "--fps|1 to 1000"),
    "fps negative": (gen("--fps", "-5"), "--fps|1 to 1000"),
    "fps huge": (gen("--fps", "1e9"), "--fps|1 to 1000"),
    "fps nan": (gen("--fps", "nan"), "--fps"),
    "fps text": (gen("--fps", "fast"), "--fps|invalid"),
    "start frame huge": (gen("--start-frame", "1e12"), "--start-frame|-1048574 to 1048574"),
    "start frame far negative": (gen("--start-frame", "-2e6"), "--start-frame|-1048574 to 1048574"),
    "start frame inf": (gen("--start-frame", "inf"), "--start-frame"),
    "amplitude inf": (gen("--amplitude", "inf"), "--amplitude|0 to 10"),
    "amplitude negative": (gen("--amplitude", "-1"), "--amplitude"),
    "amplitude nan": (gen("--amplitude", "nan"), "--amplitude"),
    "resolution zero with preview": (gen("--resolution", "0x0", "--preview", "p.mp4"), "--resolution|0x0"),
    "resolution odd": (gen("--resolution", "641x360", "--preview", "p.mp4"), "--resolution|even"),
    "resolution huge": (gen("--resolution", "100000x100000"), "--resolution|7680"),
    "resolution text": (gen("--resolution", "big"), "--resolution|640x360"),
    "engine unknown": (gen("--engine", "POVRAY"), "--engine|invalid choice"),
    "quality unknown": (gen("--quality", "ultra", "--preview", "p.mp4"), "--quality|draft, standard, high|'ultra'"),
    "quality samples outside Blender's range": (gen("--quality", "64"), "--quality|5, 8, 11, 16 or 32|'64'"),
    "quality empty": (gen("--quality", ""), "--quality"),
    "bones unknown": (gen("--bones", "LEGS"), "--bones|invalid choice"),
    "audio missing": (gen(audio="missing.wav"), "--audio|missing.wav|not found"),
    "audio is a directory": (gen(audio="dir.wav"), "--audio|is a directory"),
    "audio empty": (gen(audio="empty.wav"), "--audio|empty"),
    "out is the audio": (gen(audio=str(SPEECH), out=str(SPEECH)), "--out|.blend"),
    "out is the audio, same suffix": (gen(audio="speech.blend", out="speech.blend"), "--out|also an input"),
    "out wrong suffix": (gen(out="o.txt"), "--out|.blend"),
    "out is a directory": (gen(out="dir.blend"), "--out|directory"),
    "out under a file": (gen(out="a.txt/o.blend"), "--out|not a folder"),
    "preview wrong suffix": (gen("--preview", "p.avi"), "--preview|.mp4"),
    "preview under a file": (gen("--preview", "a.txt/sub/p.mp4"), "--preview|not a folder"),
    "preview in an unwritable folder": (gen("--preview", "/proc/1/p.mp4"), "--preview"),
    "bvh wrong suffix": (gen("--bvh", "o.txt"), "--bvh|.bvh"),
    "bvh is a directory": (gen("--bvh", "dir.bvh"), "--bvh|directory"),
    "bvh is the rig": (gen("--bvh", "rig.bvh", rig="rig.bvh"), "--bvh|also an input"),
    "blend missing": (gen("--blend", "missing.blend"), "--blend|not found"),
    "blend wrong suffix": (gen("--blend", "a.txt"), "--blend|.blend"),
    "rig file missing": (gen(rig="missing.fbx"), "--rig|missing.fbx|not found"),
    "rig is a directory": (gen(rig="dir.fbx"), "--rig|directory"),
    "rig empty name": (gen(rig=" "), "--rig"),
    "model folder missing": (gen("--model", "nomodel"), "--model|does not exist"),
    "bone map file missing": (gen("--bone-map", "missing.json"), "--bone-map|not found"),
    "frames empty": (gen("--frames", ""), "--frames|empty"),
    "frames reversed": (gen("--frames", "90-30"), "--frames|90-30|reversed"),
    "frames one frame": (gen("--frames", "30-30"), "--frames|at least 3"),
    "frames not a range": (gen("--frames", "30:90"), "--frames|A-B|'30:90'"),
    "frames past Blender's last frame": (gen("--frames", "1-99999999"), "--frames|-1048574 to 1048574"),
    "frames of 5000 digits": (gen("--frames", "1-" + "9" * 5000), "--frames|5000 digits|-1048574 to 1048574"),
    "frames of 5000 characters": (gen("--frames", "x" * 5000), "--frames|A-B|5000 characters"),
    "frames with a whole-motion BVH": (gen("--frames", "30-90", "--bvh", "o.bvh"), "--bvh|--frames"),
    "keep poses with a value": (gen("--keep-poses=yes"), "--keep-poses|ignored explicit argument"),
    "jobs zero": (["stimuli", "plan.toml", "--out", "study", "--jobs", "0"], "--jobs|1 to 64"),
    "jobs negative": (["stimuli", "plan.toml", "--out", "study", "--jobs", "-1"], "--jobs|1 to 64"),
    "jobs huge": (["stimuli", "plan.toml", "--out", "study", "--jobs", "100000"], "--jobs|1 to 64"),
    "jobs text": (["stimuli", "plan.toml", "--out", "study", "--jobs", "two"], "--jobs|invalid"),
    "shard zero": (["stimuli", "plan.toml", "--out", "study", "--shard", "0/2"], "--shard"),
    "shard past the end": (["stimuli", "plan.toml", "--out", "study", "--shard", "3/2"], "--shard"),
    "shard text": (["stimuli", "plan.toml", "--out", "study", "--shard", "half"], "--shard"),
    "plan missing": (["stimuli", "missing.toml", "--out", "study"], "plan|not found"),
    "plan is a directory": (["stimuli", "dir.toml", "--out", "study"], "plan|directory"),
    "plan wrong suffix": (["stimuli", "a.txt", "--out", "study"], "plan|.toml"),
    "stimuli out is a file": (["stimuli", "plan.toml", "--out", "a.txt"], "--out|is a file"),
    "plan without segments": (["stimuli", "plan.toml", "--out", "study"], "plan.toml"),
}


def slurm(*extra, out="study"):
    return ["stimuli", "study.toml", "--out", out, "--slurm", "3", *extra]


# --slurm N: nothing written, nothing submitted (the folder's snapshot shows both: a submitted
# array would have left study/ and study/slurm/render.sbatch first).
CASES.update({
    "slurm zero": (["stimuli", "study.toml", "--out", "study", "--slurm", "0"], "--slurm|1 to 1000|0"),
    "slurm negative": (["stimuli", "study.toml", "--out", "study", "--slurm", "-2"], "--slurm|1 to 1000"),
    "slurm text": (["stimuli", "study.toml", "--out", "study", "--slurm", "three"], "--slurm|integer"),
    "slurm huge": (["stimuli", "study.toml", "--out", "study", "--slurm", "5000"], "--slurm|1 to 1000"),
    "slurm more tasks than jobs": (["stimuli", "study.toml", "--out", "study", "--slurm", "9", "--submit"],
                                   "--slurm 9|only 8 jobs"),
    "slurm with a bad plan": (["stimuli", "plan.toml", "--out", "study", "--slurm", "2"], "plan.toml"),
    "slurm with shard": (slurm("--shard", "1/2"), "--shard|--slurm"),
    "partition without slurm": (["stimuli", "study.toml", "--out", "study", "--partition", "ci"],
                                "--partition|needs --slurm"),
    "submit without slurm": (["stimuli", "study.toml", "--out", "study", "--submit"], "--submit|needs --slurm"),
    "status with submit": (slurm("--status", "--submit"), "--status|--submit"),
    "status of no study": (["stimuli", "study.toml", "--out", "study", "--status"], "--out|no study"),
    "partition with a semicolon": (slurm("--partition", "ci;rm", "--submit"), "--partition|'ci;rm'"),
    "partition with a space": (slurm("--partition", "c i"), "--partition"),
    "partition empty": (slurm("--partition", ""), "--partition"),
    "partition with a trailing comma": (slurm("--partition", "ci,"), "--partition"),
    "time zero": (slurm("--time", "0"), "--time|00:01:00 to 365-00:00:00"),
    "time past a year": (slurm("--time", "366-00:00:00"), "--time|365-00:00:00"),
    "time with 61 minutes": (slurm("--time", "1:61:00"), "--time|'1:61:00'"),
    "time text": (slurm("--time", "soon"), "--time|HH:MM:SS"),
    "time negative": (slurm("--time", "-5"), "--time"),
    "mem zero": (slurm("--mem", "0"), "--mem|1M to 16T"),
    "mem unknown unit": (slurm("--mem", "4X"), "--mem|'4X'"),
    "mem huge": (slurm("--mem", "100T"), "--mem|16T"),
    "mem negative": (slurm("--mem", "-1G"), "--mem"),
    "cpus per task zero": (slurm("--cpus-per-task", "0"), "--cpus-per-task|1 to 1024"),
    "cpus per task huge": (slurm("--cpus-per-task", "5000"), "--cpus-per-task|1 to 1024"),
    "cpus per task text": (slurm("--cpus-per-task", "two"), "--cpus-per-task"),
    "blender missing": (slurm("--blender", "no-such-blender"), "--blender|not found"),
    "blender not executable": (slurm("--blender", "a.txt"), "--blender|not an executable"),
    "slurm out the tasks cannot write": (slurm(out="/proc/1/study"), "--out|/proc/1/study"),
    "slurm out under a file": (slurm(out="a.txt/study"), "--out"),
    "slurm out with a space": (slurm(out="my study"), "--out|spaces"),
    "slurm out with a percent sign": (slurm(out="study%A"), "--out|'%'"),
})
CASES.update({
    # These get as far as Blender (bpy imported, its temp folder made): ~2 s each.
    "rig object not in the file": (gen(rig="NoSuchArmature"), "--rig|NoSuchArmature"),
    "frames on a rig without a generated action": (gen("--frames", "10-40"), "Regenerate Range|no action|Generate Gestures first"),
})
# Rig and .blend files whose structure is broken: refused from their structure before bpy is
# imported (rig_files.py), so fast and small whatever their length fields say.
CASES.update({
    "rig file that is not an FBX": (gen(rig="garbage.fbx"), "--rig|garbage.fbx|not an FBX"),
    "rig FBX cut mid-way": (gen(rig="cut.fbx"), "--rig|cut.fbx"),
    "rig ASCII FBX": (gen(rig="ascii.fbx"), "--rig|ascii.fbx|ASCII FBX"),
    "rig glTF that is not JSON": (gen(rig="broken.gltf"), "--rig|broken.gltf|JSON"),
    "rig GLB cut off": (gen(rig="cut.glb"), "--rig|cut.glb|cut off"),
    "blend of random bytes": (gen("--blend", "random.blend"), "--blend|random.blend|not a .blend"),
})

# --simplify DEG: degrees from 0 to 45 (refused before bpy is imported).
CASES.update({
    "simplify negative": (gen("--simplify", "-1"), "--simplify|0 to 45|-1"),
    "simplify nan": (gen("--simplify", "nan"), "--simplify|0 to 45|nan"),
    "simplify above 45": (gen("--simplify", "45.5"), "--simplify|0 to 45|45.5"),
    "simplify infinite": (gen("--simplify", "inf"), "--simplify|0 to 45"),
    "simplify text": (gen("--simplify", "few"), "--simplify|0 to 45|'few'"),
})


@pytest.mark.parametrize("name", list(CASES))
def test_bad_input_is_refused_with_one_line(folder, name):
    args, words = CASES[name]
    before = snapshot(folder)
    done = run_batch(folder, args)
    assert_refused(done, folder, before, 2, words)


def test_submit_without_sbatch_on_the_path_is_refused_with_one_line(folder):
    """--submit where SLURM's commands are not installed: one line, nothing written."""
    before = snapshot(folder)
    # This Python's folder only: ffprobe, sbatch and the rest of /usr/bin are not on it.
    done = run_batch(folder, slurm("--submit"), env_extra={"PATH": str(Path(sys.executable).parent)})
    assert_refused(done, folder, before, 2, "--submit|sbatch|PATH")


# Hostile rig and .blend files, each bounded in time and memory. The first is refused from its
# structure before any import; the others pass those checks (a valid header and top-level
# chain, JSON with an asset) and only Blender's importer, run in a child process with a
# bounded address space, finds out. Before that child: nested_props.fbx took 11.8 s and
# 9.7 GB, huge_accessor.gltf 28 s and 10 GB; now each takes about 1 s and 0.3 GB.
HOSTILE = {
    "rig FBX with random records": (gen(rig="hostile.fbx"), "--rig|hostile.fbx|outside the file"),
    "rig FBX whose nested record claims 2**30 properties":
        (gen(rig="nested_props.fbx"), "--rig|nested_props.fbx|memory"),
    "rig FBX whose nested array claims 16 GB": (gen(rig="nested_array.fbx"), "--rig|nested_array.fbx|memory"),
    "rig FBX whose nested record ends past the file":
        (gen(rig="nested_past_end.fbx"), "--rig|nested_past_end.fbx|cannot read it"),
    "rig FBX cut mid-way with its top level mended":
        (gen(rig="cut_mended.fbx"), "--rig|cut_mended.fbx|failed to read complete nested block"),
    "rig glTF whose accessor claims 500 million vertices":
        (gen(rig="huge_accessor.gltf"), "--rig|huge_accessor.gltf|memory"),
    "rig glTF whose buffer claims 1 TB": (gen(rig="huge_buffer.gltf"), "--rig|huge_buffer.gltf|memory"),
    "blend whose data block claims 1 TB": (gen("--blend", "huge_block.blend"), "--blend|huge_block.blend|cannot read it"),
    "scene whose character is a hostile FBX":
        (["scene", "hostile_scene.toml", "--out", "o.blend"], "hostile_scene.toml|'Guest'|nested_props.fbx|memory"),
}


@pytest.mark.parametrize("name", list(HOSTILE))
def test_a_hostile_rig_is_one_line_in_seconds_and_little_memory(folder, name):
    """The importer's traceback and warnings never reach the user (they go to the run's log,
    which a refused run does not keep); no process of the run grows past 1 GB (at most two
    live at once: batch.py and its import check)."""
    args, words = HOSTILE[name]
    before = snapshot(folder)
    done, took, peak_kb = run_measured(folder, args)
    assert_refused(done, folder, before, 2, words)
    assert done.stderr.strip().startswith("error:") and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert not done.stdout.strip(), done.stdout
    assert took < 5.0 and 2 * peak_kb < 1_000_000, (took, peak_kb)  # measured about 1 s, 280 MB


def test_a_failed_write_leaves_the_old_blend_whole(folder):
    """A file-size limit (as a full disk): saving the .blend fails half-way; the earlier
    o.blend stays byte for byte, and no temporary file is left."""
    before = snapshot(folder)
    limit = 200_000  # bytes: well below the .blend with the character (~600 kB)

    def small_files():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    done = run_batch(folder, gen("--bvh", "o.bvh"), preexec_fn=small_files)
    assert_refused(done, folder, before, 2, "o.blend")


def test_ctrl_c_during_the_preview_render_stops_at_once_and_keeps_the_old_files(folder):
    """SIGINT while the preview renders: exit 130 within 2 s with one line, the earlier
    .blend, BVH and MP4 unchanged, no partial video, no temporary files or folders."""
    before = snapshot(folder)
    env = dict(os.environ, TMPDIR=str(folder / "systmp"))
    proc = subprocess.Popen([sys.executable, str(BATCH), *gen("--bvh", "o.bvh", "--preview", "p.mp4",
                                                              "--resolution", "640x360")],
                            cwd=folder, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        for line in proc.stdout:  # the render starts once this line is out
            if line.startswith("rendering"):
                break
        else:
            pytest.fail(f"the preview render never started: {proc.stderr.read()[-2000:]}")
        # Inside the render once its video file is open (a fixed wait would be past the end of
        # the ~90 frames on a machine with a GPU: 25 s here on software rendering).
        deadline = time.monotonic() + 120
        while not any(p.stat().st_size for p in folder.glob(".p.*.mp4")) and proc.poll() is None \
                and time.monotonic() < deadline:
            time.sleep(0.01)
        assert proc.poll() is None and any(folder.glob(".p.*.mp4"))
        sent = time.monotonic()
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
        took = time.monotonic() - sent
        stderr = proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr[-2000:]
    assert took < 2.0, f"exited {took:.2f} s after SIGINT"
    assert stderr.strip().splitlines()[-1] == "interrupted"
    assert "Traceback" not in stderr and not any(ln.startswith("error:") for ln in stderr.splitlines())
    assert snapshot(folder) == before
    assert not list((folder / "systmp").iterdir())


@pytest.mark.parametrize("after", [0.2, 0.6, 1.5])
def test_ctrl_c_while_blender_starts_leaves_no_temp_folder(folder, after):
    """SIGINT while bpy is being imported, in batch.py or in the child that reads the rig
    first (Blender makes its blender_XXXXXX session folder then, before it says where): the
    run's own temp folders go, Blender's with them."""
    before = snapshot(folder)
    env = dict(os.environ, TMPDIR=str(folder / "systmp"))
    proc = subprocess.Popen([sys.executable, str(BATCH), *gen()], cwd=folder, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    try:
        time.sleep(after)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode in (130, 0), proc.stderr.read()[-2000:]  # 0: it finished first
    assert not list((folder / "systmp").iterdir())
    if proc.returncode == 130:
        assert snapshot(folder) == before


def test_blenders_own_session_folder_is_removed_by_an_interrupted_run(extension):
    """Issue 33: inside Blender's binary (``blender -b -P batch.py``) the session folder exists
    before the script starts; it is noted at once, so a Ctrl-C while the options are checked
    (before bpy is asked for) removes it too. Here the wheel's own folder stands in for it."""
    process = extension.module("addon.headless.process")
    tempdir = Path(bpy.app.tempdir)
    assert tempdir.name.startswith("blender_")
    process.RUN.dirs.discard(tempdir)
    process.note_blender_tempdir()
    try:
        assert tempdir in process.RUN.dirs
    finally:
        process.RUN.dirs.discard(tempdir)  # this test process still needs it


def test_a_test_session_of_an_old_wheel_leaves_no_blender_folder(tmp_path):
    """Issue 33: before 5.0 the test session leaves with os._exit (tests/conftest.py), which
    skipped Blender's removal of its blender_XXXXXX folder: one was left per run."""
    own = tmp_path / "tmp"
    own.mkdir()
    # The nested session makes its own Blender user folder: the one named in the environment is
    # this session's, with the extension installed in it.
    nested_env = {k: v for k, v in os.environ.items()
                  if k not in ("DDCCCAE_TEST_BLENDER_USER", "BLENDER_USER_RESOURCES")}
    nested_env["TMPDIR"] = str(own)
    done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--tier=bpy",
                           "tests/blender/test_bad_input_batch.py", "-k", "digits"],
                          cwd=Path(__file__).resolve().parents[2], capture_output=True, text=True,
                          env=nested_env, timeout=300)
    assert done.returncode == 0, done.stdout[-2000:]
    assert [p.name for p in own.iterdir() if p.name.startswith("blender_")] == []


def test_a_good_run_leaves_only_its_outputs(folder):
    """The outputs replace the earlier ones; nothing else appears (no temporary files, and
    Blender's own temp folder is gone although the script ends with os._exit)."""
    before = snapshot(folder)
    done = run_batch(folder, gen("--bvh", "o.bvh"))
    assert done.returncode == 0, done.stderr[-2000:]
    after = snapshot(folder)
    assert set(after) == set(before) | {"o.log"}  # o.log: Blender's own messages of the run
    assert b"User property type" in after["o.log"]  # the FBX importer's, not on the terminal
    assert after["o.bvh"].startswith(b"HIERARCHY")
    bpy.ops.wm.open_mainfile(filepath=str(folder / "o.blend"))  # a whole .blend with the keys
    assert any(o.type == "ARMATURE" and o.animation_data and o.animation_data.action for o in bpy.data.objects)
    assert after["p.mp4"] == before["p.mp4"]  # not asked for: untouched
    assert not list((folder / "systmp").iterdir())


def _study_plan(character) -> str:
    """Two jobs: one segment, natural motion and the mean pose, one participant."""
    return study_plan(name="broken character", seed=3, with_audio=False, character=character,
                      segments=((12.0, 13.0),), conditions=("N", "MP"), participants=1)


def _renderer_jobs(pid: int) -> dict[int, str]:
    """The renderer processes of ``batch.py stimuli`` (process ``pid``): {pid: the temp folder
    its parent gave it, which names its job}."""
    found = {}
    for kid in Path(f"/proc/{pid}/task/{pid}/children").read_text().split():
        try:
            if b"render-job" in Path(f"/proc/{kid}/cmdline").read_bytes():
                env = dict(item.split(b"=", 1) for item in Path(f"/proc/{kid}/environ").read_bytes().split(b"\0")
                           if b"=" in item)
                found[int(kid)] = env.get(b"TMPDIR", b"").decode()
        except OSError:
            pass
    return found


@pytest.mark.parametrize("character, words", [
    ("garbage.fbx", "character|garbage.fbx|not an FBX"),  # refused by its structure
    ("cut_mended.fbx", "character|cut_mended.fbx|cannot read it"),  # by the bounded import check
    ("nested_props.fbx", "character|nested_props.fbx|memory"),
])
def test_a_stimuli_plan_with_a_broken_character_is_refused_before_anything_is_written(folder, character, words):
    """A plan whose character Blender's importer cannot read, or would take gigabytes
    reading: one line naming the character before any study file or renderer (each renderer
    would otherwise import it again), in seconds and little memory."""
    plan = folder / "study.toml"
    plan.write_text(_study_plan(folder / character))
    before = snapshot(folder)
    done, took, peak_kb = run_measured(folder, ["stimuli", "study.toml", "--out", "study"])
    assert_refused(done, folder, before, 2, words)
    assert took < 30 and peak_kb < 2 ** 20, (took, peak_kb)


def test_a_failed_stimuli_run_leaves_no_partial_folder_and_keeps_complete_videos(folder):
    """A study run that fails: one job's renderer is killed at every attempt while the other
    job renders (so the renderers made ``.partial``). Exit 1 with one error line; an earlier
    broken video stays byte for byte; no ``.partial`` folder, no temp folder; only the
    renderers' log and the video rendered are new."""
    from ddcccae_core import study as stimuli

    plan = folder / "study.toml"
    plan.write_text(_study_plan(GENEA2020_FBX))
    out = folder / "study"
    jobs = stimuli.write_study(plan, out, report=lambda *_: None).jobs
    assert len(jobs) == 2
    failing, other = jobs
    (out / failing["output"]).parent.mkdir(parents=True, exist_ok=True)
    (out / failing["output"]).write_bytes(b"an earlier, broken video")
    before = snapshot(folder)
    env = dict(os.environ, TMPDIR=str(folder / "systmp"))
    env.pop("DDCCCAE_DEBUG", None)
    proc = subprocess.Popen([sys.executable, str(BATCH), "stimuli", str(plan), "--out", str(out)], cwd=folder,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        killed = set()  # the failing job's renderer, at each of its attempts
        while proc.poll() is None:
            for kid, tmpdir in _renderer_jobs(proc.pid).items():
                if f"ddcccae-render-{failing['id']}-" in tmpdir and kid not in killed:
                    with contextlib.suppress(OSError):
                        os.kill(kid, signal.SIGKILL)
                    killed.add(kid)
            time.sleep(0.01)
        stdout, stderr = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
    error_lines = [ln for ln in stderr.splitlines() if ln.startswith("error:")]
    assert proc.returncode == 1, stdout[-2000:] + stderr[-2000:]
    assert error_lines == ["error: 1 of 2 stimuli failed"], stderr[-2000:]
    assert "Traceback" not in stderr and "Traceback" not in stdout
    after = snapshot(folder)
    new = {"study/blender.log", "study/" + other["output"]}
    assert set(after) == set(before) | new, set(after) ^ set(before)
    assert {k: v for k, v in after.items() if k not in new} == before
    assert "renderer died (SIGKILL)" in stdout and stimuli_video_complete(out / other["output"], other)
    assert not (out / ".partial").exists()
    assert not list((folder / "systmp").iterdir())


def stimuli_video_complete(path: Path, job: dict) -> bool:
    from ddcccae_core.study import video

    return video.is_complete(path, duration_s=round(job["duration_s"] * 20) / 20, with_audio=False, fps=20)
