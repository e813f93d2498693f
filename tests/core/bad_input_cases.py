"""Hostile and mistaken input for every ``python -m ddcccae_core`` command, as data.

Each :class:`Case` builds its files in an empty folder and gives the command line. The
contract every case must meet (tests/core/test_bad_input_cli.py checks it in-process):
exit status 2, exactly one stderr line and it starts with ``error:``, no traceback, every
file that existed before the run byte-identical after it, no temporary file left behind,
and nothing new written (an empty folder made for ``--out`` is allowed).

Run as a script it measures the contract against the command line in subprocesses, each
under a time limit and an address-space limit (so a case that hangs or allocates without
bound is counted, not suffered), and prints the counts per entry point::

    .venv/bin/python -m tests.core.bad_input_cases [--timeout 30] [--memory 4000000000] [--notes "issue 33"]

:data:`KEEPS` are runs that must succeed and keep what the user made (a filled-in link map).

Placeholders in ``argv``: ``{d}`` the case's folder, ``{fx}`` tests/fixtures, ``{model}``
the bundled model folder.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
FIXTURES = ROOT / "tests" / "fixtures"
MODEL = ROOT / "ddcccae_core" / "models" / "default"
SPEECH = FIXTURES / "speech" / "arctic_a0007.wav"  # 4.0 s, 16 kHz
SCOTT_WAV = FIXTURES / "beat_scott" / "2_scott_0_1_1.wav"  # 64.1 s
SCOTT_BVH = FIXTURES / "beat_scott" / "2_scott_0_1_1.bvh"  # 957 frames at 15 fps
RIG = ROOT / "examples" / "genea2020_gesturer.fbx"
SENTINEL = b"existing output: must survive\n"


# ----------------------------------------------------------------------------- file builders


def wav(path: Path, *, sr: int = 16000, seconds: float = 1.0, value: float | None = None,
        subtype: str = "PCM_16") -> None:
    import soundfile

    n = int(round(sr * seconds))
    t = np.arange(n) / sr
    x = (0.3 * np.sin(2 * np.pi * 220 * t)) if value is None else np.full(n, value)
    soundfile.write(str(path), x.astype(np.float64 if subtype == "DOUBLE" else np.float32), sr, subtype=subtype)


def wav_header(path: Path, *, sr: int, n_samples: int = 64, bits: int = 16) -> None:
    """A PCM WAV written byte by byte (soundfile refuses some hostile headers)."""
    block = bits // 8
    data = b"\0" * (n_samples * block)
    fmt = struct.pack("<HHIIHH", 1, 1, sr, min(sr * block, 2**32 - 1), block, bits)
    path.write_bytes(b"RIFF" + struct.pack("<I", 4 + 8 + len(fmt) + 8 + len(data)) + b"WAVE"
                     + b"fmt " + struct.pack("<I", len(fmt)) + fmt + b"data" + struct.pack("<I", len(data)) + data)


_HIERARCHY = (ROOT / "ddcccae_core" / "data" / "trinity_skeleton.bvh").read_text().split("MOTION")[0]
_CHANNELS = sum(int(line.split()[1]) for line in _HIERARCHY.splitlines() if line.strip().startswith("CHANNELS"))
_ZERO_ROW = " ".join(["0.0"] * _CHANNELS)


def bvh_text(*, frames: int = 60, frame_time: str = "0.05", header_frames: str | None = None) -> str:
    rows = "\n".join([_ZERO_ROW] * frames)
    return (_HIERARCHY + f"MOTION\nFrames: {header_frames or frames}\nFrame Time: {frame_time}\n" + rows + "\n")


def model_copy(d: Path, name: str = "model", edit: Callable[[dict], None] | None = None,
               weights: bytes | None = None) -> Path:
    out = d / name
    shutil.copytree(MODEL, out)
    if edit is not None:
        meta = json.loads((out / "model.json").read_text())
        edit(meta)
        (out / "model.json").write_text(json.dumps(meta))
    if weights is not None:
        (out / "weights.npz").write_bytes(weights)
    return out


class _Exploit:
    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        import os

        return os.system, (f"touch {self.marker}",)


def plan_toml(**over) -> str:
    """A small valid plan (2 segments x natural + mean pose); ``over`` replaces sections'
    text: study, render, segments, conditions, participants, attention."""
    parts = {
        "study": 'name = "t"\nseed = 3',
        "render": f'character = "{RIG}"',
        "segments": f'audio = "{SCOTT_WAV}"\nbvh = "{SCOTT_BVH}"\nstart_s = 10.0\nend_s = 14.0\n\n'
                    f'[[segments]]\naudio = "{SCOTT_WAV}"\nbvh = "{SCOTT_BVH}"\nstart_s = 30.0\nend_s = 34.0',
        "conditions": 'name = "N"\nkind = "natural"\n\n[[conditions]]\nname = "MP"\nkind = "mean_pose"',
        "participants": "count = 2",
        "attention": "per_participant = 1",
    }
    parts.update(over)
    return (f"[study]\n{parts['study']}\n\n[render]\n{parts['render']}\n\n[[segments]]\n{parts['segments']}\n\n"
            f"[[conditions]]\n{parts['conditions']}\n\n[participants]\n{parts['participants']}\n\n"
            f"[attention]\n{parts['attention']}\n")


def key_json(**over) -> dict:
    key = {"format": "ddcccae-stimulus-key", "version": 1, "study": "t", "conditions": ["N", "MP"],
           "stimuli": {"aaaa": {"segment": 1, "condition": "N", "attention_check": None},
                       "bbbb": {"segment": 1, "condition": "MP", "attention_check": None}}}
    key.update(over)
    return key


def results_json(stimuli=None) -> dict:
    stimuli = stimuli if stimuli is not None else [{"video": "aaaa", "score": 80}, {"video": "bbbb", "score": 20}]
    return {"format": "ddcccae-ratings", "version": 1, "participant": "P01",
            "trials": [{"page": "page-01", "stimuli": stimuli}]}


def train_toml(train: str = "", model: str = "") -> str:
    """A one-epoch training preset; ``train`` lines (``key = value``) replace its [train] keys."""
    keys = {"epochs_dcccae": "1", "epochs_regression": "1", "epochs_postfilter": "1"}
    for line in filter(None, train.splitlines()):
        k, v = line.split("=", 1)
        keys[k.strip()] = v.strip()
    body = "\n".join(f"{k} = {v}" for k, v in keys.items())
    # [train] first: the model text may open sub-tables ([model.speech_ae]) that must come last
    return f"[train]\n{body}\n\n[model]\nsystem = \"d-dcccae\"\nspeech_kind = \"wave\"\n{model}\n"


def write(d: Path, name: str, content) -> Path:
    path = d / name
    path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif isinstance(content, (dict, list, int)) or content is None:
        path.write_text(json.dumps(content))
    else:
        path.write_text(content)
    return path


# ----------------------------------------------------------------------------- cases


@dataclass
class Case:
    id: str
    argv: list[str]
    setup: Callable[[Path], None] = lambda d: None
    expect: int = 2
    notes: str = ""
    forbid: list[str] = field(default_factory=list)  # files that must not appear (e.g. an exploit's marker)

    def args(self, d: Path) -> list[str]:
        return [a.format(d=d, fx=FIXTURES, model=MODEL) for a in self.argv]


def _out(d: Path, name: str = "out.npy") -> None:
    write(d, name, SENTINEL)


def _speech(d: Path, name: str = "speech.wav") -> None:
    shutil.copy(SPEECH, d / name)


def _motion(d: Path, **kw) -> None:
    write(d, "take.bvh", bvh_text(**kw))


def _both(*fns):
    def run(d: Path):
        for fn in fns:
            fn(d)
    return run


CASES: list[Case] = []


def case(id, argv, setup=lambda d: None, **kw):
    CASES.append(Case(id, argv.split() if isinstance(argv, str) else argv, setup, **kw))


# --- usage (argparse) -------------------------------------------------------------------------
case("usage/no-command", "")
case("usage/unknown-command", "frobnicate")
case("usage/unknown-option", "features --colour red {d}/speech.wav -o {d}/out.npy", _speech)
case("usage/features-no-output", "features {d}/speech.wav", _speech)
case("usage/features-bad-kind", "features --kind mel {d}/speech.wav -o {d}/out.npy", _speech)
case("usage/ratings-alpha-not-a-number", "ratings {d}/r.json --out {d}/t --alpha lots",
     lambda d: write(d, "r.json", results_json()))

# --- features ---------------------------------------------------------------------------------
case("features/audio-missing", "features {d}/nothing.wav -o {d}/out.npy", _out)
case("features/audio-is-a-directory", "features {d}/folder -o {d}/out.npy",
     lambda d: ((d / "folder").mkdir(), _out(d)))
case("features/audio-empty-file", "features {d}/empty.wav -o {d}/out.npy",
     lambda d: (write(d, "empty.wav", b""), _out(d)))
case("features/audio-binary-garbage", "features {d}/noise.wav -o {d}/out.npy",
     lambda d: (write(d, "noise.wav", np.random.default_rng(0).bytes(5000)), _out(d)))
case("features/audio-is-text", "features {d}/notes.wav -o {d}/out.npy",
     lambda d: (write(d, "notes.wav", "hello\n" * 100), _out(d)))
case("features/audio-is-a-named-pipe", "features {d}/pipe.wav -o {d}/out.npy",
     lambda d: (os.mkfifo(d / "pipe.wav"), _out(d)))  # reading it would wait forever for a writer
case("features/wav-header-only", "features {d}/hdr.wav -o {d}/out.npy",
     lambda d: (wav_header(d / "hdr.wav", sr=16000, n_samples=0), _out(d)))
case("features/wav-1-hz", "features {d}/slow.wav -o {d}/out.npy",
     lambda d: (wav_header(d / "slow.wav", sr=1, n_samples=64), _out(d)))
case("features/wav-huge-rate", "features {d}/fast.wav -o {d}/out.npy",
     lambda d: (wav_header(d / "fast.wav", sr=3_000_000_000, n_samples=64), _out(d)))
case("features/samples-1e30", "features {d}/loud.wav -o {d}/out.npy",
     lambda d: (wav(d / "loud.wav", value=1e30, subtype="FLOAT"), _out(d)))
case("features/samples-nan", "features {d}/nan.wav -o {d}/out.npy",
     lambda d: (wav(d / "nan.wav", value=float("nan"), subtype="FLOAT"), _out(d)))
case("features/audio-shorter-than-a-frame", "features {d}/tick.wav -o {d}/out.npy",
     lambda d: (wav(d / "tick.wav", seconds=0.01), _out(d)))
case("features/output-in-proc", "features {d}/speech.wav -o /proc/x.npy", _speech)
case("features/output-in-sys", "features {d}/speech.wav -o /sys/x.npy", _speech)
case("features/output-txt-suffix", "features {d}/speech.wav -o {d}/out.txt",
     _both(_speech, lambda d: _out(d, "out.txt")))
case("features/output-no-suffix", "features {d}/speech.wav -o {d}/out", _speech)
case("features/output-dev-full", "features {d}/speech.wav -o /dev/full", _speech)
case("features/output-is-a-directory", "features {d}/speech.wav -o {d}/out.npy",
     lambda d: (_speech(d), (d / "out.npy").mkdir()))
case("features/output-under-a-file", "features {d}/speech.wav -o {d}/speech.wav/out.npy", _speech)
case("features/output-equals-input", "features {d}/speech.npy -o {d}/speech.npy",
     lambda d: shutil.copy(SPEECH, d / "speech.npy"))

# --- positions --------------------------------------------------------------------------------
case("positions/fps-1e9", "positions {d}/take.bvh -o {d}/out.npy --fps 1e9", _both(_motion, _out))
case("positions/fps-1e-9", "positions {d}/take.bvh -o {d}/out.npy --fps 1e-9", _both(_motion, _out))
case("positions/fps-nan", "positions {d}/take.bvh -o {d}/out.npy --fps nan", _both(_motion, _out))
case("positions/fps-inf", "positions {d}/take.bvh -o {d}/out.npy --fps inf", _both(_motion, _out))
case("positions/fps-zero", "positions {d}/take.bvh -o {d}/out.npy --fps 0", _both(_motion, _out))
case("positions/fps-negative", "positions {d}/take.bvh -o {d}/out.npy --fps -20", _both(_motion, _out))
case("positions/fps-word", "positions {d}/take.bvh -o {d}/out.npy --fps fast", _both(_motion, _out))
case("positions/frame-time-1e300", "positions {d}/take.bvh -o {d}/out.npy",
     _both(lambda d: _motion(d, frame_time="1e300"), _out))
case("positions/frame-time-1e-300", "positions {d}/take.bvh -o {d}/out.npy",
     _both(lambda d: _motion(d, frame_time="1e-300"), _out))
case("positions/frame-time-zero", "positions {d}/take.bvh -o {d}/out.npy",
     _both(lambda d: _motion(d, frame_time="0"), _out))
case("positions/frames-header-huge", "positions {d}/take.bvh -o {d}/out.npy",
     _both(lambda d: _motion(d, header_frames="100000000000"), _out))
case("positions/frames-header-negative", "positions {d}/take.bvh -o {d}/out.npy",
     _both(lambda d: _motion(d, header_frames="-1"), _out))
case("positions/zero-frames", "positions {d}/take.bvh -o {d}/out.npy",
     _both(lambda d: _motion(d, frames=0), _out))
case("positions/bvh-missing", "positions {d}/none.bvh -o {d}/out.npy", _out)
case("positions/bvh-is-a-directory", "positions {d}/take.bvh -o {d}/out.npy",
     lambda d: ((d / "take.bvh").mkdir(), _out(d)))
case("positions/bvh-empty", "positions {d}/take.bvh -o {d}/out.npy",
     lambda d: (write(d, "take.bvh", b""), _out(d)))
case("positions/bvh-binary", "positions {d}/take.bvh -o {d}/out.npy",
     lambda d: (write(d, "take.bvh", np.random.default_rng(1).bytes(3000)), _out(d)))
case("positions/bvh-truncated", "positions {d}/take.bvh -o {d}/out.npy",
     lambda d: (write(d, "take.bvh", bvh_text()[:-2000]), _out(d)))
case("positions/bvh-without-the-45-joints", "positions {fx}/pymo/AV_8Walk_Meredith_HVHA_Rep1.bvh -o {d}/out.npy", _out)
case("positions/output-in-proc", "positions {d}/take.bvh -o /proc/x.npy", _motion)
case("positions/output-txt-suffix", "positions {d}/take.bvh -o {d}/out.txt", _motion)
case("positions/output-equals-input", "positions {d}/take.npy -o {d}/take.npy",
     lambda d: write(d, "take.npy", bvh_text()))

# --- generate ---------------------------------------------------------------------------------
case("generate/audio-missing", "generate {d}/none.wav -o {d}/out.bvh", lambda d: _out(d, "out.bvh"))
case("generate/audio-is-a-directory", "generate {d}/folder -o {d}/out.bvh",
     lambda d: ((d / "folder").mkdir(), _out(d, "out.bvh")))
case("generate/audio-garbage", "generate {d}/noise.wav -o {d}/out.bvh",
     lambda d: (write(d, "noise.wav", np.random.default_rng(2).bytes(4000)), _out(d, "out.bvh")))
case("generate/wav-1-hz", "generate {d}/slow.wav -o {d}/out.bvh",
     lambda d: (wav_header(d / "slow.wav", sr=1, n_samples=64), _out(d, "out.bvh")))
case("generate/samples-1e30", "generate {d}/loud.wav -o {d}/out.bvh",
     lambda d: (wav(d / "loud.wav", value=1e30, subtype="FLOAT"), _out(d, "out.bvh")))
case("generate/output-txt-suffix", "generate {d}/speech.wav -o {d}/out.txt",
     _both(_speech, lambda d: _out(d, "out.txt")))
case("generate/output-dev-full", "generate {d}/speech.wav -o /dev/full", _speech)
case("generate/output-in-proc", "generate {d}/speech.wav -o /proc/x.bvh", _speech)
case("generate/output-is-a-directory", "generate {d}/speech.wav -o {d}/out.bvh",
     lambda d: (_speech(d), (d / "out.bvh").mkdir()))
case("generate/output-equals-input", "generate {d}/speech.npy -o {d}/speech.npy",
     lambda d: shutil.copy(SPEECH, d / "speech.npy"))
case("generate/model-missing", "generate {d}/speech.wav --model {d}/nomodel -o {d}/out.bvh",
     _both(_speech, lambda d: _out(d, "out.bvh")))
case("generate/model-is-a-file", "generate {d}/speech.wav --model {d}/speech.wav -o {d}/out.bvh",
     _both(_speech, lambda d: _out(d, "out.bvh")))
case("generate/model-sizes-abc", "generate {d}/speech.wav --model {d}/model -o {d}/out.bvh",
     _both(_speech, lambda d: _out(d, "out.bvh"),
           lambda d: model_copy(d, edit=lambda m: m["networks"]["regression"].update(sizes="abc"))))
case("generate/model-sizes-floats", "generate {d}/speech.wav --model {d}/model -o {d}/out.bvh",
     _both(_speech, lambda d: model_copy(d, edit=lambda m: m["networks"]["regression"].update(sizes=[1e12, 2.5]))))
case("generate/model-networks-null", "generate {d}/speech.wav --model {d}/model -o {d}/out.bvh",
     _both(_speech, lambda d: _out(d, "out.bvh"), lambda d: model_copy(d, edit=lambda m: m.update(networks=None))))
case("generate/model-speech-list", "generate {d}/speech.wav --model {d}/model -o {d}/out.bvh",
     _both(_speech, lambda d: _out(d, "out.bvh"), lambda d: model_copy(d, edit=lambda m: m.update(speech=[]))))
case("generate/model-motion-string", "generate {d}/speech.wav --model {d}/model -o {d}/out.bvh",
     _both(_speech, lambda d: model_copy(d, edit=lambda m: m.update(motion="cm"))))
case("generate/model-config-null", "generate {d}/speech.wav --model {d}/model -o {d}/out.bvh",
     _both(_speech, lambda d: model_copy(d, edit=lambda m: m.update(config=None))))
case("generate/model-context-huge", "generate {d}/speech.wav --model {d}/model -o {d}/out.bvh",
     _both(_speech, lambda d: model_copy(d, edit=lambda m: m["config"].update(context=10**12))))
case("generate/model-postfilter-window-string", "generate {d}/speech.wav --model {d}/model -o {d}/out.bvh",
     _both(_speech, lambda d: model_copy(d, edit=lambda m: m["config"]["postfilter"].update(window="x"))))
case("generate/model-json-a-list", "generate {d}/speech.wav --model {d}/model -o {d}/out.bvh",
     _both(_speech, lambda d: (model_copy(d), write(d, "model/model.json", [1, 2]))))
case("generate/model-json-not-json", "generate {d}/speech.wav --model {d}/model -o {d}/out.bvh",
     _both(_speech, lambda d: (model_copy(d), write(d, "model/model.json", "{ nope"))))
case("generate/model-json-binary", "generate {d}/speech.wav --model {d}/model -o {d}/out.bvh",
     _both(_speech, lambda d: (model_copy(d), write(d, "model/model.json", b"\xff\xfe\0\x01" * 50))))
case("generate/model-weights-garbage", "generate {d}/speech.wav --model {d}/model -o {d}/out.bvh",
     _both(_speech, lambda d: model_copy(d, weights=b"PK\3\4" + b"\0" * 100)))
case("generate/model-weights-pickled", "generate {d}/speech.wav --model {d}/model -o {d}/out.bvh",
     _both(_speech, lambda d: (model_copy(d), np.savez(d / "model" / "weights.npz",
                                                          **{"regression.0.kernel": np.array([{}], dtype=object)}))))
case("generate/model-normalisation-nan", "generate {d}/speech.wav --model {d}/model -o {d}/out.bvh",
     _both(_speech, lambda d: model_copy(d, edit=lambda m: m["speech"]["normalisation"].update(std="NaN"))))


def _weights_as(d: Path, change) -> None:
    """The bundled weights with ``change(name, array) -> array`` applied to each, saved plainly."""
    with np.load(MODEL / "weights.npz", allow_pickle=False) as npz:
        arrays = {k: change(k, npz[k]) for k in npz.files}
    np.savez(d / "model" / "weights.npz", **arrays)


# absurd numbers: a body 1e38 cm from its hips, int8 weights, weights of 1e9 (each is named)
for style in ("model", "matched"):
    case(f"generate/model-motion-mean-1e38-{style}",
         f"generate {{d}}/speech.wav --model {{d}}/model --style {style} -o {{d}}/out.bvh",
         _both(_speech, lambda d: _out(d, "out.bvh"), lambda d: model_copy(d, edit=lambda m: m["motion"]["normalisation"].update(
             mean=[1e38] * len(m["motion"]["normalisation"]["mean"])))))
case("generate/model-speech-std-1e30", "generate {d}/speech.wav --model {d}/model -o {d}/out.bvh",
     _both(_speech, lambda d: model_copy(d, edit=lambda m: m["speech"]["normalisation"].update(
         std=[1e30] * len(m["speech"]["normalisation"]["std"])))))
case("generate/model-normalisation-booleans", "generate {d}/speech.wav --model {d}/model -o {d}/out.bvh",
     _both(_speech, lambda d: model_copy(d, edit=lambda m: m["motion"]["normalisation"].update(
         std=[True] * len(m["motion"]["normalisation"]["std"])))))
case("generate/model-weights-int8", "generate {d}/speech.wav --model {d}/model --style model -o {d}/out.bvh",
     _both(_speech, lambda d: _out(d, "out.bvh"), lambda d: (model_copy(d), _weights_as(d, lambda k, a: a.astype(np.int8)))))
case("generate/model-weights-1e9", "generate {d}/speech.wav --model {d}/model -o {d}/out.bvh",
     _both(_speech, lambda d: (model_copy(d), _weights_as(d, lambda k, a: a * np.float32(4e9)))))

# --- analyse / evaluate -----------------------------------------------------------------------
case("analyse/data-missing", "analyse --data {d}/nocorpus --quiet")
case("analyse/data-is-a-file", "analyse --data {d}/speech.wav --quiet", _speech)
case("analyse/data-empty-folder", "analyse --data {d}/corpus --quiet", lambda d: (d / "corpus").mkdir())
case("analyse/out-is-a-file", "analyse --data {fx}/beat_scott --out {d}/table --quiet",
     lambda d: write(d, "table", SENTINEL))
case("analyse/out-in-proc", "analyse --data {fx}/beat_scott --out /proc/table --quiet")
case("analyse/model-bad-json", "analyse --data {fx}/beat_scott --model {d}/model --quiet",
     lambda d: model_copy(d, edit=lambda m: m.update(networks=None)))
case("evaluate/model-missing", "evaluate --model {d}/nomodel --data {fx}/beat_scott --quiet")
case("evaluate/data-missing", "evaluate --model {model} --data {d}/nocorpus --quiet")
case("evaluate/out-is-a-file", "evaluate --model {model} --data {fx}/beat_scott --out {d}/eval --quiet",
     lambda d: write(d, "eval", SENTINEL))
case("evaluate/out-in-proc", "evaluate --model {model} --data {fx}/beat_scott --out /proc/eval --quiet")
case("evaluate/model-speech-list", "evaluate --model {d}/model --data {fx}/beat_scott --quiet",
     lambda d: model_copy(d, edit=lambda m: m.update(speech=[])))


def _npy(array: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, array)
    return buf.getvalue()


def _short_bvh(d: Path, name: str, frames: int) -> None:
    """The BEAT take's BVH cut to its first ``frames`` frames (15 fps)."""
    text = SCOTT_BVH.read_text()
    head, motion = text.split("MOTION", 1)
    lines = motion.strip().splitlines()
    write(d, name, head + "MOTION\n" + f"Frames: {frames}\n" + lines[1] + "\n" + "\n".join(lines[2:2 + frames]) + "\n")


def _short_corpus(d: Path) -> None:
    """A corpus of one 4 s take: too short to split off 25 s of validation."""
    import soundfile

    x, sr = soundfile.read(str(SCOTT_WAV), dtype="float32")
    (d / "corpus").mkdir()
    soundfile.write(str(d / "corpus" / "take.wav"), x[:4 * sr], sr)
    _short_bvh(d, "corpus/take.bvh", 60)


GEN = "evaluate --motion {d}/gen --data {fx}/beat_scott --quiet"
case("evaluate/motion-no-files", GEN, lambda d: write(d, "gen/readme.txt", b"no motion here\n"))
case("evaluate/motion-missing", GEN)
case("evaluate/motion-other-skeleton", GEN,
     lambda d: write(d, "gen/2_scott_0_1_1.bvh", (FIXTURES / "pymo" / "AV_8Walk_Meredith_HVHA_Rep1.bvh").read_bytes()))
case("evaluate/motion-shorter-than-a-window", GEN, lambda d: _short_bvh(d, "gen/2_scott_0_1_1.bvh", 10))
case("evaluate/motion-length-fits-nothing", GEN, lambda d: _short_bvh(d, "gen/2_scott_0_1_1.bvh", 200))
case("evaluate/motion-nan", GEN,
     lambda d: write(d, "gen/x.npy", _npy(np.full((100, 45, 3), np.nan, np.float32))))
case("evaluate/motion-npy-44-joints", GEN, lambda d: write(d, "gen/x.npy", _npy(np.zeros((100, 44, 3), np.float32))))
case("evaluate/corpus-without-validation-part", "evaluate --motion {d}/gen --data {d}/corpus --quiet",
     lambda d: (_short_corpus(d), write(d, "gen/take.npy", _npy(np.zeros((80, 45, 3), np.float32)))))
case("evaluate/measures-unknown", "evaluate --model {model} --data {fx}/beat_scott --measures fgd,beats --quiet")
case("evaluate/fgd-window-odd", "evaluate --model {model} --data {fx}/beat_scott --fgd-window 31 --quiet")
case("evaluate/fgd-seeds-0", "evaluate --model {model} --data {fx}/beat_scott --fgd-seeds 0 --quiet")
case("evaluate/no-model-no-motion", "evaluate --data {fx}/beat_scott --quiet")
case("evaluate/fgd-encoders-is-a-file", "evaluate --model {model} --data {fx}/beat_scott --fgd-encoders {d}/enc --quiet",
     lambda d: write(d, "enc", SENTINEL))

# --- train ------------------------------------------------------------------------------------
case("train/config-missing", "train --config {d}/none.toml --data {fx}/beat_scott --out {d}/run --quiet")
case("train/config-is-a-directory", "train --config {d}/cfg --data {fx}/beat_scott --out {d}/run --quiet",
     lambda d: (d / "cfg").mkdir())
case("train/config-binary", "train --config {d}/c.toml --data {fx}/beat_scott --out {d}/run --quiet",
     lambda d: write(d, "c.toml", b"\xff\xfe\x00garbage\x00" * 20))
case("train/config-not-toml", "train --config {d}/c.toml --data {fx}/beat_scott --out {d}/run --quiet",
     lambda d: write(d, "c.toml", "[model\nsystem = "))
case("train/batch-size-zero", "train --config {d}/c.toml --data {fx}/beat_scott --out {d}/run --quiet",
     lambda d: write(d, "c.toml", train_toml("batch_size = 0")))
case("train/lr-string", "train --config {d}/c.toml --data {fx}/beat_scott --out {d}/run --quiet",
     lambda d: write(d, "c.toml", train_toml('lr = "fast"')))
case("train/lr-nan", "train --config {d}/c.toml --data {fx}/beat_scott --out {d}/run --quiet",
     lambda d: write(d, "c.toml", train_toml("lr = nan")))
case("train/epochs-negative", "train --config {d}/c.toml --data {fx}/beat_scott --out {d}/run --quiet",
     lambda d: write(d, "c.toml", train_toml("epochs_regression = -5")))
case("train/epochs-huge", "train --config {d}/c.toml --data {fx}/beat_scott --out {d}/run --quiet",
     lambda d: write(d, "c.toml", train_toml("epochs_regression = 1000000000000")))
case("train/threads-zero", "train --config {d}/c.toml --data {fx}/beat_scott --out {d}/run --quiet",
     lambda d: write(d, "c.toml", train_toml("threads = 0")))
case("train/context-string", "train --config {d}/c.toml --data {fx}/beat_scott --out {d}/run --quiet",
     lambda d: write(d, "c.toml", train_toml(model='context = "three"')))
case("train/hidden-string", "train --config {d}/c.toml --data {fx}/beat_scott --out {d}/run --quiet",
     lambda d: write(d, "c.toml", train_toml(model='[model.speech_ae]\nhidden = "abc"')))
case("train/hidden-huge", "train --config {d}/c.toml --data {fx}/beat_scott --out {d}/run --quiet",
     lambda d: write(d, "c.toml", train_toml(model="[model.motion_ae]\nhidden = [1000000000]")))
case("train/model-table-is-a-number", "train --config {d}/c.toml --data {fx}/beat_scott --out {d}/run --quiet",
     lambda d: write(d, "c.toml", "model = 5\n"))
case("train/out-is-a-file", "train --config {d}/c.toml --data {fx}/beat_scott --out {d}/run --quiet",
     lambda d: (write(d, "c.toml", train_toml()), write(d, "run", SENTINEL)))
case("train/out-in-proc", "train --config {d}/c.toml --data {fx}/beat_scott --out /proc/run --quiet",
     lambda d: write(d, "c.toml", train_toml()))
case("train/data-missing", "train --config {d}/c.toml --data {d}/nocorpus --out {d}/run --quiet",
     lambda d: write(d, "c.toml", train_toml()))

# --- export -----------------------------------------------------------------------------------
case("export/checkpoint-is-text", "export {d}/ckpt.pt --out {d}/model",
     lambda d: write(d, "ckpt.pt", "this is not a checkpoint\n"))
case("export/checkpoint-malicious-pickle", "export {d}/ckpt.pt --out {d}/model",
     lambda d: write(d, "ckpt.pt", pickle.dumps(_Exploit(str(d / "PWNED")))), forbid=["PWNED"])
case("export/checkpoint-custom-class", "export {d}/ckpt.pt --out {d}/model",
     lambda d: _torch_save(d / "ckpt.pt", {"format": "ddcccae-checkpoint", "obj": Path("/etc")}))
case("export/checkpoint-empty", "export {d}/ckpt.pt --out {d}/model",
     lambda d: write(d, "ckpt.pt", b""))
case("export/checkpoint-missing", "export {d}/ckpt.pt --out {d}/model")
case("export/checkpoint-is-a-directory", "export {d}/ckpt --out {d}/model",
     lambda d: (d / "ckpt").mkdir())
case("export/checkpoint-wrong-dict", "export {d}/ckpt.pt --out {d}/model",
     lambda d: _torch_save(d / "ckpt.pt", {"format": "ddcccae-checkpoint", "version": 1,
                                           "progress": {"stage": "done"}, "config": 5}))
case("export/out-is-a-file", "export {d}/ckpt.pt --out {d}/model",
     lambda d: (write(d, "ckpt.pt", b"x"), write(d, "model", SENTINEL)))
case("export/metrics-not-json", "export {d}/ckpt.pt --out {d}/model --metrics {d}/m.json",
     lambda d: (write(d, "ckpt.pt", b"x"), write(d, "m.json", "{oops")))
case("export/metrics-a-list", "export {d}/ckpt.pt --out {d}/model --metrics {d}/m.json",
     lambda d: (write(d, "ckpt.pt", b"x"), write(d, "m.json", [1, 2])))

# --- plan -------------------------------------------------------------------------------------
case("plan/plan-is-a-directory", "plan {d}/plan --out {d}/study", lambda d: (d / "plan").mkdir())
case("plan/plan-missing", "plan {d}/none.toml --out {d}/study")
case("plan/plan-empty", "plan {d}/p.toml --out {d}/study", lambda d: write(d, "p.toml", ""))
case("plan/plan-binary", "plan {d}/p.toml --out {d}/study",
     lambda d: write(d, "p.toml", np.random.default_rng(3).bytes(2000)))
case("plan/out-is-a-file", "plan {d}/p.toml --out {d}/study",
     lambda d: (write(d, "p.toml", plan_toml()), write(d, "study", SENTINEL)))
case("plan/out-in-proc", "plan {d}/p.toml --out /proc/study", lambda d: write(d, "p.toml", plan_toml()))
# a model folder whose weights are broken is refused at plan time, not 17 s into rendering
case("plan/model-weights-broken", "plan {d}/p.toml --out {d}/study",
     lambda d: (model_copy(d, weights=b"PK\3\4" + b"\0" * 100),
                write(d, "p.toml", plan_toml(conditions=f'name = "N"\nkind = "natural"\n\n[[conditions]]\n'
                                                         f'name = "SB"\nkind = "model"\nmodel = "{d}/model"'))))
case("plan/model-weights-int8", "plan {d}/p.toml --out {d}/study",
     lambda d: (model_copy(d), _weights_as(d, lambda k, a: a.astype(np.int8)),
                write(d, "p.toml", plan_toml(conditions=f'name = "N"\nkind = "natural"\n\n[[conditions]]\n'
                                                         f'name = "SB"\nkind = "model"\nmodel = "{d}/model"'))))
case("plan/hemvip-is-a-file", "plan {d}/p.toml --out {d}/study",
     lambda d: (write(d, "p.toml", plan_toml()), write(d, "study/hemvip", SENTINEL)))
case("plan/participants-100000000", "plan {d}/p.toml --out {d}/study",
     lambda d: write(d, "p.toml", plan_toml(participants="count = 100000000")))
case("plan/participants-float", "plan {d}/p.toml --out {d}/study",
     lambda d: write(d, "p.toml", plan_toml(participants="count = 2.5")))
case("plan/split-0.001", "plan {d}/p.toml --out {d}/study",
     lambda d: write(d, "p.toml", plan_toml(segments=f'audio = "{SCOTT_WAV}"\nbvh = "{SCOTT_BVH}"\nsplit_s = 0.001')))
case("plan/attention-pool-huge", "plan {d}/p.toml --out {d}/study",
     lambda d: write(d, "p.toml", plan_toml(attention="per_participant = 1\npool = 100000000")))
case("plan/prefix-parent", "plan {d}/p.toml --out {d}/study",
     lambda d: write(d, "p.toml", plan_toml(participants='count = 2\nprefix = "../../x"')))
case("plan/prefix-absolute", "plan {d}/p.toml --out {d}/study",
     lambda d: write(d, "p.toml", plan_toml(participants=f'count = 2\nprefix = "{d}/abs/P"')))
case("plan/seed-string", "plan {d}/p.toml --out {d}/study",
     lambda d: write(d, "p.toml", plan_toml(study='seed = "abc"')))
case("plan/render-fps-1e9", "plan {d}/p.toml --out {d}/study",
     lambda d: write(d, "p.toml", plan_toml(render=f'character = "{RIG}"\nfps = 1e9')))
case("plan/render-resolution-huge", "plan {d}/p.toml --out {d}/study",
     lambda d: write(d, "p.toml", plan_toml(render=f'character = "{RIG}"\nresolution = [1000000, 1000000]')))
case("plan/lead-in-huge", "plan {d}/p.toml --out {d}/study",
     lambda d: write(d, "p.toml", plan_toml(render=f'character = "{RIG}"\nlead_in_s = 1e300')))
case("plan/conditions-a-number", "plan {d}/p.toml --out {d}/study",
     lambda d: write(d, "p.toml", plan_toml().replace('[[conditions]]\nname = "N"\nkind = "natural"\n\n'
                                                      '[[conditions]]\nname = "MP"\nkind = "mean_pose"', "")
                     .replace("[study]", "conditions = 5\n[study]")))
case("plan/output-equals-plan", "plan {d}/study/key.json --out {d}/study",
     lambda d: write(d, "study/key.json", plan_toml()))
case("plan/video-url-without-id", "plan {d}/p.toml --out {d}/study --video-url videos/x.mp4",
     lambda d: write(d, "p.toml", plan_toml()))
_SM = f'name = "SM"\nkind = "model"\nmodel = "{MODEL}"\nstyle = "matched"'
case("plan/allow-overlap-a-string", "plan {d}/p.toml --out {d}/study",
     lambda d: write(d, "p.toml", plan_toml(conditions=_SM + '\nallow_overlap = "yes"')))


def _segment_only_library(d: Path) -> None:
    """A library holding nothing but segment 1's capture: empty once it is excluded."""
    from ddcccae_core.motion import bvh
    from ddcccae_core.matching import library

    natural = bvh.upper_body_positions(bvh.read_bvh(SCOTT_BVH), fps=20)
    library.save(library.from_clips([natural[150:320]], names=["piece"]), d / "only.npz")
    write(d, "p.toml", plan_toml(conditions=_SM + f'\nlibrary = "{d}/only.npz"'))


case("plan/library-empty-after-exclusion", "plan {d}/p.toml --out {d}/study", _segment_only_library)

def _video_map(rows=None, *, hemvip: str = ""):
    """A plan (with ``hemvip`` as its [hemvip] table) and a link map: one Vimeo link for each
    of its stimuli, then ``rows(ids)`` edits the rows ``[[id, file, url], ...]``."""
    def setup(d: Path):
        from ddcccae_core import study as stimuli

        plan = write(d, "p.toml", plan_toml())
        ids = list(stimuli.expand(stimuli.load_plan(plan)).key["stimuli"])  # the same with any [hemvip]
        if hemvip:
            write(d, "p.toml", plan_toml() + f"\n[hemvip]\n{hemvip}\n")
        table = [[v, f"videos/{v}.mp4", f"https://vimeo.com/{900000000 + i}"] for i, v in enumerate(ids)]
        if rows is not None:
            table = rows(table)
        write(d, "map.csv", "id,file,url\n" + "".join(",".join(r) + "\n" for r in table))
    return setup


_PM = "plan {d}/p.toml --out {d}/study --video-urls {d}/map.csv"
case("plan/video-urls-unknown-id", _PM, _video_map(lambda t: t + [["zzzzzzzzzzzz", "videos/z.mp4", "https://vimeo.com/1"]]))
case("plan/video-urls-duplicate-id", _PM, _video_map(lambda t: t + [t[0]]))
case("plan/video-urls-missing-id", _PM, _video_map(lambda t: t[1:]))
case("plan/video-urls-empty-url", _PM, _video_map(lambda t: [t[0][:2] + [""]] + t[1:]))
case("plan/video-urls-not-http", _PM, _video_map(lambda t: [t[0][:2] + ["ftp://vimeo.com/1"]] + t[1:]))
case("plan/video-urls-not-vimeo", _PM, _video_map(lambda t: [t[0][:2] + ["https://cdn.example.org/v.mp4"]] + t[1:]))
case("plan/video-urls-no-url-column", _PM, lambda d: (write(d, "p.toml", plan_toml()), write(d, "map.csv", "id,file\n")))
case("plan/video-urls-missing", _PM, lambda d: write(d, "p.toml", plan_toml()))
case("plan/video-urls-binary", _PM, lambda d: (write(d, "p.toml", plan_toml()), write(d, "map.csv", b"\xff\xfe\x00" * 40)))
case("plan/hemvip-flavour-unknown", _PM, _video_map(hemvip='flavour = "genea2024"'))
case("plan/hemvip-flavour-a-number", _PM, _video_map(hemvip="flavour = 2023"))
case("plan/hemvip-base-url-not-http", _PM, _video_map(hemvip='base_url = "study.example.org"'))
case("plan/hemvip-unknown-key", _PM, _video_map(hemvip='flavor = "master"'))
case("plan/hemvip-video-urls-missing", "plan {d}/p.toml --out {d}/study",
     _video_map(hemvip='video_urls = "none.csv"'))
case("video-map/study-missing", "video-map {d}/study --out {d}/map.csv")
case("video-map/nothing-rendered", "video-map {d}/study --out {d}/map.csv",
     lambda d: write(d, "study/jobs.json", {"format": "ddcccae-stimulus-jobs", "version": 1, "study": "t",
                                            "jobs": [{"id": "aaaa", "output": "videos/aaaa.mp4"}]}))
case("video-map/out-not-csv", "video-map {d}/study --out {d}/map.txt",
     lambda d: (write(d, "study/jobs.json", {"format": "ddcccae-stimulus-jobs", "version": 1, "study": "t",
                                             "jobs": [{"id": "aaaa", "output": "videos/aaaa.mp4"}]}),
                write(d, "study/videos/aaaa.mp4", b"\0")))


# --- ratings ----------------------------------------------------------------------------------
def _ratings(results=None, key=None, *, extra=None):
    def setup(d: Path):
        write(d, "r.json", results if results is not None else results_json())
        write(d, "key.json", key if key is not None else key_json())
        write(d, "table/table.md", SENTINEL)
        if extra:
            extra(d)
    return setup


_R = "ratings {d}/r.json --key {d}/key.json --out {d}/table"
case("ratings/video-id-a-list", _R, _ratings(results_json([{"video": ["aaaa"], "score": 50}])))
case("ratings/video-id-a-dict", _R, _ratings(results_json([{"video": {"id": "aaaa"}, "score": 50}])))
case("ratings/key-string-values", _R, _ratings(key=key_json(stimuli={"aaaa": "N", "bbbb": "MP"})))
case("ratings/key-without-condition", _R,
     _ratings(key=key_json(stimuli={"aaaa": {"segment": 1}, "bbbb": {"segment": 1}})))
case("ratings/key-conditions-5", _R, _ratings(key=key_json(conditions=5)))
case("ratings/key-condition-twice", _R, _ratings(key=key_json(conditions=["N", "N", "MP"])))
case("ratings/key-attention-check-a-string", _R,
     _ratings(key=key_json(stimuli={"aaaa": {"segment": 1, "condition": "N", "attention_check": "yes"},
                                    "bbbb": {"segment": 1, "condition": "MP", "attention_check": None}})))
case("ratings/results-a-folder", "ratings {d}/results --key {d}/key.json --out {d}/table",
     _ratings(extra=lambda d: (d / "results").mkdir()))
case("ratings/results-missing", "ratings {d}/none.json --key {d}/key.json --out {d}/table", _ratings())
case("ratings/results-not-json", _R, _ratings(results="{not json"))
case("ratings/results-binary", _R, _ratings(results=b"\xff\xfe\x00\x01" * 40))
case("ratings/results-a-number", _R, _ratings(results=5))
case("ratings/trial-stimuli-a-string", _R,
     _ratings(results={"participant": "P01", "trials": [{"page": "p", "stimuli": "aaaa"}]}))
case("ratings/participant-a-list", _R,
     _ratings(results={"participant": ["P01"], "trials": [{"page": "p", "stimuli": []}]}))
case("ratings/score-huge", _R, _ratings(results_json([{"video": "aaaa", "score": 1e308}])))
case("ratings/key-a-folder", "ratings {d}/r.json --key {d}/k --out {d}/table",
     _ratings(extra=lambda d: (d / "k").mkdir()))
case("ratings/alpha-nan", _R + " --alpha nan", _ratings())


def hemvip_session(responses, *, test_id="t", user="5f00000000000000000000a1", page="P01:page-01") -> dict:
    """A session as HEMVIP's database export holds it (tools/export_data.py's output.json)."""
    return {"_id": "6b2bf03be5f041c8b6783f91", "testId": test_id, "userId": user,
            "participant": {"name": [], "response": []}, "config": f"/configs/{test_id}/{user}",
            "trials": [{"id": page, "type": "video", "responses": [
                {"stimulus": v, "score": sc, "comment": None, "time": 1000} for v, sc in responses]}],
            "ended": "2026-12-23 16:00:00.000000"}


_HV = [("aaaa", "80"), ("bbbb", "20")]
case("ratings/hemvip-export-of-another-test", _R, _ratings([hemvip_session(_HV, test_id="other")]))
case("ratings/hemvip-export-empty", _R, _ratings([]))
case("ratings/hemvip-score-not-numeric", _R, _ratings([hemvip_session([("aaaa", "eighty"), ("bbbb", "20")])]))
case("ratings/hemvip-score-empty", _R, _ratings([hemvip_session([("aaaa", ""), ("bbbb", "20")])]))
case("ratings/hemvip-stimulus-not-in-key", _R, _ratings([hemvip_session([("zzzz", "80"), ("bbbb", "20")])]))
case("ratings/hemvip-at-without-key-pages", _R, _ratings([hemvip_session([("at", "80"), ("bbbb", "20")])]))
case("ratings/hemvip-pages-of-two-participants", _R,
     _ratings([dict(hemvip_session(_HV), trials=hemvip_session(_HV)["trials"]
                    + hemvip_session(_HV, page="P02:page-02")["trials"])]))
case("ratings/hemvip-posted-body-broken", _R, _ratings("sessionJSON={\"testId\": "))
case("ratings/alpha-above-1", _R + " --alpha 2", _ratings())
case("ratings/alpha-pairwise-negative", _R + " --alpha-pairwise -0.5", _ratings())
case("ratings/out-is-a-file", "ratings {d}/r.json --key {d}/key.json --out {d}/t2",
     _ratings(extra=lambda d: write(d, "t2", SENTINEL)))
case("ratings/output-equals-results", "ratings {d}/table/summary.json --key {d}/key.json --out {d}/table",
     _ratings(extra=lambda d: write(d, "table/summary.json", results_json())))
case("ratings/out-in-proc", "ratings {d}/r.json --key {d}/key.json --out /proc/table", _ratings())


# --- issue 33: the new options under hostile input (links, overwritten files, HEMVIP exports) ---
# notes="issue 33: <kind>" marks them for `--notes "issue 33"` (the counts); <kind> is
# link (a link or base URL that must be refused), file (a file that must survive), crash (a
# traceback before).
_I33 = "issue 33: "


def _link(url):
    return _video_map(lambda t: [t[0][:2] + [url]] + t[1:])


for _name, _url in [("script-in-link", 'https://vimeo.com/1"><script>alert(1)</script>'),
                    ("javascript-path", "https://vimeo.com/javascript:alert(1)"),
                    ("plain-http", "http://vimeo.com/900000000"),
                    ("user-info", "https://vimeo.com@evil.example/1"),
                    ("port", "https://vimeo.com:8443/1"),
                    ("control-character", "https://vimeo.com/1\x07"),
                    ("fragment-script", "https://vimeo.com/1#<img src=x onerror=alert(1)>")]:
    case(f"plan/issue33-link-{_name}", _PM, _link(_url), notes=_I33 + "link")
for _name, _base in [("user-info", "https://vimeo.com@evil.example"), ("quote", 'https://study.example.org/\\"x'),
                     ("http", "http://study.example.org"), ("query", "https://study.example.org/?next=evil")]:
    case(f"plan/issue33-base-url-{_name}", _PM, _video_map(hemvip=f'base_url = "{_base}"'), notes=_I33 + "link")
case("plan/issue33-map-field-200kB", _PM, _video_map(lambda t: [t[0][:2] + ["https://vimeo.com/" + "1" * 200_000]] + t[1:]),
     notes=_I33 + "crash")


def _study_with_a_video(d: Path, *, key_csv: bool = True) -> None:
    write(d, "study/jobs.json", {"format": "ddcccae-stimulus-jobs", "version": 1, "study": "t",
                                 "jobs": [{"id": "aaaa", "output": "videos/aaaa.mp4"},
                                          {"id": "bbbb", "output": "videos/bbbb.mp4"}]})
    write(d, "study/videos/aaaa.mp4", b"\0")
    if key_csv:
        write(d, "study/key.csv", SENTINEL)


_VM = "video-map {d}/study --out {d}/map.csv"
case("video-map/issue33-out-is-the-study-key", "video-map {d}/study --out {d}/study/key.csv", _study_with_a_video,
     notes=_I33 + "file")
case("video-map/issue33-out-in-the-study-hemvip-folder", "video-map {d}/study --out {d}/study/hemvip/P01.csv",
     lambda d: (_study_with_a_video(d), write(d, "study/hemvip/P01.csv", SENTINEL)), notes=_I33 + "file")
case("video-map/issue33-out-is-another-csv", _VM,
     lambda d: (_study_with_a_video(d), write(d, "map.csv", "name,score\nann,3\n")), notes=_I33 + "file")
case("video-map/issue33-out-is-a-map-of-another-study", _VM,
     lambda d: (_study_with_a_video(d), write(d, "map.csv", "id,file,url\nzzzz,videos/zzzz.mp4,https://vimeo.com/5\n")),
     notes=_I33 + "file")
case("video-map/issue33-out-holds-a-hostile-link", _VM,
     lambda d: (_study_with_a_video(d), write(d, "map.csv", 'id,file,url\naaaa,videos/aaaa.mp4,http://vimeo.com/5\n')),
     notes=_I33 + "link")


def _digits(n: int) -> str:
    return "1" + "0" * (n - 1)


def _raw(name: str, text: str):
    return lambda d: write(d, name, text)


def _ratings_raw(results_text: str, key: dict | None = None):
    return _ratings(extra=lambda d: (write(d, "r.json", results_text), write(d, "key.json", key or key_json())))


case("ratings/issue33-score-401-digits", _R, _ratings_raw(
    '{"participant": "P01", "trials": [{"page": "p", "stimuli": [{"video": "aaaa", "score": ' + _digits(401) + '}]}]}'),
    notes=_I33 + "crash")
case("ratings/issue33-attention-check-10-to-400", _R, _ratings_raw(
    '{"participant": "P01", "trials": [{"page": "p", "stimuli": [{"video": "aaaa", "score": 50, "attention_check": '
    + _digits(401) + '}]}]}'), notes=_I33 + "crash")
case("ratings/issue33-integer-4401-digits", _R, _ratings_raw('{"participant": "P01", "n": ' + _digits(4401) + '}'),
     notes=_I33 + "crash")
case("ratings/issue33-float-overflows", _R, _ratings_raw(
    '{"participant": "P01", "trials": [{"page": "p", "stimuli": [{"video": "aaaa", "score": 1e400}]}]}'),
    notes=_I33 + "crash")
case("ratings/issue33-nested-200000", _R, _ratings_raw("[" * 200_000), notes=_I33 + "crash")
case("ratings/issue33-key-nested-200000", _R, _ratings(extra=lambda d: write(d, "key.json", "[" * 200_000)),
     notes=_I33 + "crash")
case("ratings/issue33-posted-session-huge-integer", _R, _ratings_raw(
    'sessionJSON={"testId": "t", "userId": "u", "trials": [{"id": "P01:page-01", "type": "video", "responses": '
    '[{"stimulus": "aaaa", "score": ' + _digits(500) + '}]}]}'), notes=_I33 + "crash")
case("ratings/issue33-key-pages-a-list", _R,
     _ratings([hemvip_session([("at", "80"), ("bbbb", "20")])], key=key_json(pages=[{"id": "page-01"}])),
     notes=_I33 + "crash")
case("ratings/issue33-key-pages-of-numbers", _R,
     _ratings([hemvip_session([("at", "80"), ("bbbb", "20")])], key=key_json(pages={"P01": [5]})),
     notes=_I33 + "crash")


@dataclass
class Keeps:
    """A run that must succeed (exit 0) and keep what the user made: ``check(d)`` lists what
    was lost (empty: nothing)."""

    id: str
    argv: list[str]
    setup: Callable[[Path], None]
    check: Callable[[Path], list[str]]
    notes: str = ""

    def args(self, d: Path) -> list[str]:
        return [a.format(d=d, fx=FIXTURES, model=MODEL) for a in self.argv]


def _filled_map(d: Path) -> None:
    _study_with_a_video(d)
    write(d, "study/videos/bbbb.mp4", b"\0")
    write(d, "map.csv", "id,file,url\naaaa,videos/aaaa.mp4,https://vimeo.com/900000001\n")


def _links_kept(d: Path) -> list[str]:
    import csv

    rows = {r["id"]: r["url"] for r in csv.DictReader((d / "map.csv").open())}
    problems = [] if rows.get("aaaa") == "https://vimeo.com/900000001" else [f"the typed link of aaaa lost: {rows}"]
    return problems + ([] if rows.get("bbbb") == "" else [f"no row for the new video bbbb: {rows}"])


KEEPS = [Keeps("video-map/issue33-over-a-filled-in-map", _VM.split(), _filled_map, _links_kept, notes=_I33 + "file")]


def _npy_header(d: Path, frames: int) -> None:
    """A .npy whose header names ``frames`` float32 (T, 45, 3) frames over 100 real ones."""
    import io

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f4", "fortran_order": False, "shape": (frames, 45, 3)})
    write(d, "gen/x.npy", buf.getvalue() + np.zeros((100, 45, 3), np.float32).tobytes())


case("evaluate/issue33-npy-header-10-to-12-frames", GEN, lambda d: _npy_header(d, 10 ** 12), notes=_I33 + "crash")
case("evaluate/issue33-npy-header-more-than-it-holds", GEN, lambda d: _npy_header(d, 5000), notes=_I33 + "crash")


def _torch_save(path: Path, obj) -> None:
    import torch

    torch.save(obj, path)


# ----------------------------------------------------------------------------- checking


def snapshot(d: Path) -> dict[str, bytes | None]:
    """Every file under ``d`` (relative path -> bytes; None for a folder or a named pipe,
    which must not be read)."""
    out = {}
    for p in sorted(d.rglob("*")):
        rel = str(p.relative_to(d))
        out[rel] = p.read_bytes() if p.is_file() else None
    return out


def damage(before: dict, after: dict, forbid=()) -> list[str]:
    """What a run changed that it must not: altered or removed files, new files (folders may appear)."""
    problems = [f"changed or removed: {k}" for k, v in before.items() if v is not None and after.get(k) != v]
    problems += [f"new file: {k}" for k, v in after.items() if k not in before and v is not None]
    problems += [f"forbidden file: {name}" for name in forbid if name in after]
    return problems


def classify(status: int | None, stderr: str) -> str:
    """One of: clear, traceback, hang, accepted, unclear (exit 2 but not exactly one error: line)."""
    if status is None:
        return "hang"
    if "Traceback" in stderr or "MemoryError" in stderr:
        return "traceback"
    if status == 0:
        return "accepted"
    lines = [line for line in stderr.splitlines() if line.strip()]
    if status == 2 and len(lines) == 1 and lines[0].startswith("error:"):
        return "clear"
    return "unclear"


def _measure(timeout: float, memory: int, only: str | None, notes: str | None = None) -> None:
    import collections
    import os
    import subprocess
    import sys
    import tempfile

    python = sys.executable
    counts: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    with tempfile.TemporaryDirectory() as top:
        for i, c in enumerate(CASES):
            if (only and not c.id.startswith(only)) or (notes and not c.notes.startswith(notes)):
                continue
            d = Path(top) / f"case{i:03d}"
            d.mkdir()
            c.setup(d)
            before = snapshot(d)
            cmd = ["prlimit", f"--as={memory}", "timeout", "-s", "KILL", str(timeout),
                   python, "-m", "ddcccae_core", *c.args(d)]
            proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=env)
            status = None if proc.returncode in (124, 137, -9) else proc.returncode
            kind = classify(status, proc.stderr)
            harm = damage(before, snapshot(d), c.forbid)
            group = c.id.split("/")[0]
            counts[group]["tried"] += 1
            counts[group][kind] += 1
            if kind == "accepted" and c.notes.endswith("link"):
                counts[group]["links accepted"] += 1
            if any(h.startswith("changed") for h in harm):
                counts[group]["destroyed"] += 1
            if any(h.startswith("new file") for h in harm):
                counts[group]["wrote"] += 1
            last = (proc.stderr.strip().splitlines() or [""])[-1][:150]
            print(f"{kind:9s} rc={proc.returncode:<4} {c.id:45s} {last}" + (f"  [{'; '.join(harm)[:120]}]" if harm else ""),
                  flush=True)
        for i, k in enumerate(KEEPS):
            if (only and not k.id.startswith(only)) or (notes and not k.notes.startswith(notes)):
                continue
            d = Path(top) / f"keeps{i:03d}"
            d.mkdir()
            k.setup(d)
            proc = subprocess.run(["timeout", "-s", "KILL", str(timeout), python, "-m", "ddcccae_core", *k.args(d)],
                                  cwd=ROOT, capture_output=True, text=True, env=env)
            lost = k.check(d)
            kind = "traceback" if "Traceback" in proc.stderr else ("kept" if proc.returncode == 0 and not lost
                                                                   else "refused" if proc.returncode == 2 else "lost")
            group = k.id.split("/")[0]
            counts[group]["tried"] += 1
            counts[group]["traceback"] += kind == "traceback"
            counts[group]["destroyed"] += bool(lost)
            print(f"{kind:9s} rc={proc.returncode:<4} {k.id:45s} {'; '.join(lost)[:150]}", flush=True)
    cols = ["tried", "clear", "unclear", "traceback", "hang", "accepted", "links accepted", "destroyed", "wrote"]
    print("\n| entry point | " + " | ".join(cols) + " |\n|---|" + "---:|" * len(cols))
    total = collections.Counter()
    for group, c in counts.items():
        total.update(c)
        print(f"| {group} | " + " | ".join(str(c[k]) for k in cols) + " |")
    print("| **all** | " + " | ".join(str(total[k]) for k in cols) + " |")


if __name__ == "__main__":
    import argparse

    p = argparse.ArgumentParser(description="measure the bad-input contract of python -m ddcccae_core")
    p.add_argument("--timeout", type=float, default=30.0)
    p.add_argument("--memory", type=int, default=4_000_000_000, help="address-space limit, bytes")
    p.add_argument("--only", help="run the cases whose id starts with this")
    p.add_argument("--notes", help='run the cases whose notes start with this (e.g. "issue 33")')
    a = p.parse_args()
    _measure(a.timeout, a.memory, a.only, a.notes)
