"""Paths and helpers every test tier shares: ``from tests.support import ROOT, FIXTURES``; the
batch command line (:func:`batch`) and the stimulus tests' study plan (:func:`study_plan`)."""

from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FIXTURES = ROOT / "tests" / "fixtures"
#: The GENEA 2020 character (also the demo's): examples/README.md has its source and licence.
GENEA2020_FBX = ROOT / "examples" / "genea2020_gesturer.fbx"
#: The batch command line as users run it (``python addon/batch.py ...``, the bpy wheel).
BATCH = ROOT / "addon" / "batch.py"
#: A BEAT take with speech and capture (``tests/fixtures/README.md``).
BEAT_WAV = FIXTURES / "beat_scott" / "2_scott_0_1_1.wav"
BEAT_BVH = FIXTURES / "beat_scott" / "2_scott_0_1_1.bvh"


def batch(*args, timeout: float = 900, **kwargs):
    """``python addon/batch.py ARGS`` in its own process with this Python (the bpy wheel), as a
    user runs it; its output captured as text. ``kwargs`` go to subprocess.run (cwd, env)."""
    import subprocess
    import sys

    return subprocess.run([sys.executable, str(BATCH), *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, **kwargs)


#: The conditions of the test studies, by name: every kind a study can have.
CONDITIONS = {
    "N": 'kind = "natural"',
    "M": 'kind = "mismatched"',
    "SB": f'kind = "model"\nmodel = "{ROOT}/ddcccae_core/models/default"',
    "MP": 'kind = "mean_pose"',
}


def study_plan(*, name: str, seed: int, with_audio: bool = True, character=GENEA2020_FBX,
               segments=((12.0, 13.0), (44.0, 45.0)), conditions=("N", "M", "SB", "MP"),
               participants: int | None = 2, attention: int = 0) -> str:
    """The study plan (TOML) of the stimulus tests: short cuts of the BEAT take
    (``segments``, (start_s, end_s) each), rendered at 160x90, 20 fps, with 0.25 s lead-in;
    ``participants=None`` leaves the count at its default."""
    text = (f'[study]\nname = "{name}"\nseed = {seed}\nwith_audio = {str(with_audio).lower()}\n\n'
            f'[render]\ncharacter = "{character}"\nresolution = [160, 90]\nfps = 20\nlead_in_s = 0.25\n')
    for start, end in segments:
        text += f'\n[[segments]]\naudio = "{BEAT_WAV}"\nbvh = "{BEAT_BVH}"\nstart_s = {start}\nend_s = {end}\n'
    for c in conditions:
        text += f'\n[[conditions]]\nname = "{c}"\n{CONDITIONS[c]}\n'
    if participants is not None:
        text += f"\n[participants]\ncount = {participants}\n"
    return text + f"\n[attention]\nper_participant = {attention}\n"
