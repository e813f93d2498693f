"""Simplify: fewer keys within a tolerance, against dense keys on the same run.

The job: 60 s of real speech (the BEAT take, its first minute) onto the GENEA 2020 character
at 24 fps through ``generate.generate_gestures``, as a script calls it: dense keys (simplify 0,
a LINEAR key per frame) and simplified keys (simplify = the panel's default tolerance),
alternating, best of REPEATS each (the machine is shared; the minimum is the cost).

Measured on the simplified action, by Blender itself: every F-curve evaluated at every frame
(``FCurve.evaluate``), each keyed bone's rotation compared with the dense motion (the angle
of the rotation between them, degrees). Targets (issue 25, at 1 degree): <= 25 % of the
dense keys, max deviation <= 1 degree and mean <= 0.3 degrees at every frame and keyed bone,
Generate with Simplify <= 1.5x the dense time.

Then the choice of the default: the same generation written at other tolerances (key share,
max and mean deviation, the reduction's time). And Blender's own Graph Editor > Key >
Decimate (``graph.decimate``, run headless with a context override) on the dense keys made
Bézier: by ratio at the key share Simplify reached, and by its error margin, for the key
counts and rotation errors it gives. Last, a 10-minute take, dense and simplified (time only).

    .venv/bin/python bench/bench_simplify.py        (or: python3 build.py bench simplify)
"""

from __future__ import annotations

import importlib.util
import sys
import tempfile
import time
import wave
from pathlib import Path

import numpy as np

import bpy

ROOT = Path(__file__).resolve().parent.parent
RIG = ROOT / "examples" / "genea2020_gesturer.fbx"
SPEECH = ROOT / "tests" / "fixtures" / "beat_scott" / "2_scott_0_1_1.wav"
SECONDS = 60.0
FPS = 24
REPEATS = 3
SWEEP = (0.25, 0.5, 1.0, 2.0, 4.0)
DECIMATE_MARGINS = (0.0005, 0.001, 0.002, 0.004)  # graph.decimate error margins (F-curve value units)
TARGET_SHARE, TARGET_MAX, TARGET_MEAN, TARGET_TIME = 0.25, 1.0, 0.3, 1.5
LONG_SECONDS, LONG_REPEATS = 600.0, 2  # a long take too (reported, not a target)


def load_extension():
    """The repository as the extension package (its relative imports need one)."""
    spec = importlib.util.spec_from_file_location(
        "ddcccae_gestures", ROOT / "__init__.py", submodule_search_locations=[str(ROOT)])
    package = importlib.util.module_from_spec(spec)
    sys.modules["ddcccae_gestures"] = package
    spec.loader.exec_module(package)
    from ddcccae_gestures.addon import compat, generate, keyframes
    from ddcccae_gestures.addon.ui import properties
    from ddcccae_gestures.ddcccae_core.motion import keyreduce, rotations
    return generate, keyframes, compat, keyreduce, rotations, properties


def speech_wav(generate, folder: Path, seconds: float = SECONDS) -> Path:
    """``seconds`` of the BEAT take's speech as 16-bit PCM WAV (the take repeated past its end)."""
    samples, sr = generate.read_audio_file(SPEECH)
    n = int(seconds * sr)
    out = folder / f"speech_{seconds:g}s.wav"
    with wave.open(str(out), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(sr)
        tiled = np.tile(samples, n // len(samples) + 1)[:n]
        w.writeframes(np.clip(np.round(tiled * 32767), -32768, 32767).astype("<i2").tobytes())
    return out


def long_take(generate, rig, folder: Path, default: float) -> dict:
    """Best of LONG_REPEATS of Generate, dense and simplified, on LONG_SECONDS of speech (s)."""
    audio = speech_wav(generate, folder, LONG_SECONDS)
    times: dict[float, list[float]] = {0.0: [], default: []}
    for _ in range(LONG_REPEATS):
        for simplify in (0.0, default):
            t0 = time.perf_counter()
            generate.generate_gestures(bpy.context, armature=rig, audio_path=str(audio), report=lambda *_: None,
                                       options=generate.GenerateOptions(keep_previous="FAKE_USER", simplify=simplify))
            times[simplify].append(time.perf_counter() - t0)
            action = rig.animation_data.action
            rig.animation_data_clear()
            bpy.data.actions.remove(action)
    return {k: min(v) for k, v in times.items()}


def curves_by_bone(compat, rig, action) -> dict:
    """{bone name: [F-curve of channel 0..C-1]} of ``action``."""
    out: dict[str, list] = {}
    for fc in compat.action_fcurves(action, compat.active_slot(rig)):
        out.setdefault(fc.data_path.split('"')[1], []).append(fc)
    return {b: sorted(fcs, key=lambda fc: fc.array_index) for b, fcs in out.items()}


def deviation(keyreduce, rotations, curves: dict, bones, frames, quats) -> tuple[np.ndarray, int]:
    """Degrees between Blender's evaluation of ``curves`` and the dense quaternions, every
    frame x keyed bone, and the number of keys."""
    dense = rotations.make_continuous(quats / np.linalg.norm(quats, axis=2, keepdims=True))
    errors, keys = [], 0
    for b, bone in enumerate(bones):
        fcs = curves[bone]
        played = np.array([[fc.evaluate(f) for fc in fcs] for f in frames])
        errors.append(keyreduce.rotation_error_deg(played, dense[:, b], "QUATERNION"))
        keys += sum(len(fc.keyframe_points) for fc in fcs)
    return np.stack(errors, axis=1), keys


def decimate(rig, action_curves, **kwargs) -> None:
    """Blender's Graph Editor > Key > Decimate on every key of ``rig``'s action."""
    win = bpy.context.window
    area = max(win.screen.areas, key=lambda a: a.width * a.height)
    kind = area.type
    area.type = 'GRAPH_EDITOR'
    try:
        region = next(r for r in area.regions if r.type == 'WINDOW')
        with bpy.context.temp_override(window=win, screen=win.screen, area=area, region=region):
            bpy.ops.graph.select_all(action='SELECT')
            bpy.ops.graph.decimate(**kwargs)
    finally:
        area.type = kind


def main() -> int:
    generate, keyframes, compat, keyreduce, rotations, properties = load_extension()
    bpy.ops.wm.read_homefile(use_empty=False)  # a window with areas: graph.decimate needs one
    for obj in list(bpy.data.objects):
        bpy.data.objects.remove(obj)
    bpy.ops.import_scene.fbx(filepath=str(RIG))
    rig = next(o for o in bpy.data.objects if o.type == 'ARMATURE')
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = FPS, 1.0
    default = properties.DDCCCAE_PG_settings.__annotations__["simplify_tolerance"].keywords["default"]
    rig.select_set(True)
    bpy.context.view_layer.objects.active = rig

    with tempfile.TemporaryDirectory() as tmp:
        audio = speech_wav(generate, Path(tmp))
        times: dict[float, list[float]] = {0.0: [], default: []}
        jobs = {}
        for _ in range(REPEATS):
            for simplify in (0.0, default):
                t0 = time.perf_counter()
                job = generate.generate_gestures(
                    bpy.context, armature=rig, audio_path=str(audio), report=lambda *_: None,
                    options=generate.GenerateOptions(keep_previous="FAKE_USER", simplify=simplify))
                times[simplify].append(time.perf_counter() - t0)
                jobs[simplify] = job
        best = {k: min(v) for k, v in times.items()}
        bones, frames, quats = jobs[default].solve()
        assert np.array_equal(quats, jobs[0.0].solve()[2])  # the same motion both ways
        errors, keys = deviation(keyreduce, rotations, curves_by_bone(compat, rig, jobs[default].action),
                                 bones, frames, quats)
        dense_keys = len(frames) * len(bones) * 4
        share, ratio = keys / dense_keys, best[default] / best[0.0]
        print(f"bench_simplify: Generate Gestures, {SECONDS:g} s of speech -> {len(frames)} frames x "
              f"{len(bones)} bones x 4 channels = {dense_keys} dense keys at {FPS} fps "
              f"(Blender {bpy.app.version_string})")
        print(f"  dense:          {best[0.0]:6.2f} s  (runs {', '.join(f'{t:.2f}' for t in times[0.0])} s)")
        print(f"  simplify {default:g} deg: {best[default]:6.2f} s  (runs "
              f"{', '.join(f'{t:.2f}' for t in times[default])} s)  -> {ratio:.2f}x the dense time "
              f"(target <= {TARGET_TIME:g}x)")
        print(f"  keys: {keys} = {100 * share:.1f} % of dense (target <= {100 * TARGET_SHARE:g} %); "
              f"played back by Blender at every frame x keyed bone: max {errors.max():.3f} deg "
              f"(target <= {TARGET_MAX:g}), mean {errors.mean():.3f} deg (target <= {TARGET_MEAN:g})")
        ok = (share <= TARGET_SHARE and errors.max() <= TARGET_MAX and errors.mean() <= TARGET_MEAN
              and ratio <= TARGET_TIME)

        print("  tolerance sweep (the same motion; the reduction alone, then Blender's playback):")
        print("    tol deg   keys %   max deg  mean deg  p99 deg  reduce s")
        for tol in SWEEP:
            t0 = time.perf_counter()
            action = keyframes.write_rotation_keys(rig, f"sweep {tol:g}", bones, frames, quats,
                                                   keep_previous="FAKE_USER", simplify=tol)
            took = time.perf_counter() - t0
            err, n = deviation(keyreduce, rotations, curves_by_bone(compat, rig, action), bones, frames, quats)
            print(f"    {tol:7.2f}  {100 * n / dense_keys:6.1f}  {err.max():8.3f}  {err.mean():8.3f}  "
                  f"{np.percentile(err, 99):7.3f}  {took:8.2f}")

        print("  Blender's graph.decimate on the dense keys made BEZIER (auto-clamped):")
        print("    decimate                    keys %   max deg  mean deg  p99 deg  seconds")
        runs = [("RATIO", dict(mode='RATIO', factor=1.0 - share), f"ratio {share:.3f}")]
        runs += [("ERROR", dict(mode='ERROR', remove_error_margin=m), f"error margin {m:g}")
                 for m in DECIMATE_MARGINS]
        for _mode, kwargs, label in runs:
            action = keyframes.write_rotation_keys(rig, f"decimate {label}", bones, frames, quats,
                                                   keep_previous="FAKE_USER", interpolation="BEZIER")
            t0 = time.perf_counter()
            decimate(rig, action, **kwargs)
            took = time.perf_counter() - t0
            err, n = deviation(keyreduce, rotations, curves_by_bone(compat, rig, action), bones, frames, quats)
            print(f"    {label:26s}  {100 * n / dense_keys:6.1f}  {err.max():8.3f}  {err.mean():8.3f}  "
                  f"{np.percentile(err, 99):7.3f}  {took:7.2f}")
        best = long_take(generate, rig, Path(tmp), default)
        print(f"  a {LONG_SECONDS / 60:g} min take (the speech repeated), best of {LONG_REPEATS}: dense "
              f"{best[0.0]:.2f} s, simplify {default:g} deg {best[default]:.2f} s -> "
              f"{best[default] / best[0.0]:.2f}x")
    print(f"  {'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
