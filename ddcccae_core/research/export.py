"""Training checkpoint (torch) -> model folder (``model.json`` + ``weights.npz``) for the runtime.

``model.json`` fields (format_version 1; read by :func:`ddcccae_core.model.runtime.load_model`):

- ``format`` ("ddcccae-gestures-model"), ``format_version`` (1), ``system``
  ("mfcc" | "dcccae" | "d-dcccae"), ``config`` (:class:`model.ModelConfig` as a dict);
- ``speech``: ``kind`` ("wave" | "mfcc"), ``dim``, ``fps`` (20), ``normalisation``
  {``mean``, ``std``} lists of the training set's per-dimension statistics;
- ``motion``: ``joints`` (the 45 names in order), ``dim`` (135), ``fps``, ``space``,
  ``units``, ``normalisation`` {``mean``, ``std``};
- ``networks``: name -> {``sizes``: [in, hidden..., out], ``activation``}: those the
  runtime runs (speech_encoder, regression, motion_decoder, postfilter_encoder/decoder),
  plus motion_encoder for d-dcccae (used only by the evaluation's Table 1 rows);
- ``training``: the training configuration, data provenance, epochs per stage, seed, and
  ``manifest``: the takes and seconds trained on (``runtime.training_manifest``);
- ``metrics``: held-out metrics when the trainer computed them; ``card``: free-form notes.

``weights.npz``: float32 arrays ``{network}.{layer}.kernel`` ``(in, out)`` and
``{network}.{layer}.bias`` ``(out,)``; no pickled objects (the runtime loads it with
``allow_pickle=False``).
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import torch

from ..common.errors import ModelFileError
from ..common.files import check_output_dir, writing
from .model import MOTION_DIM, GestureModel, ModelConfig, json_ready, mlp_arrays
from ..model.runtime import CHAINS, FORMAT, FORMAT_VERSION, MODEL_JSON, WEIGHTS_NPZ, read_model_json, read_weights, training_manifest
from ..motion.skeleton import JOINTS

CHECKPOINT_FORMAT = "ddcccae-checkpoint"
CHECKPOINT_VERSION = 1


def load_checkpoint(path: str | Path) -> dict:
    """A training checkpoint as a plain dict (``torch.load(..., weights_only=True)``).

    Raises ModelFileError naming the file when it is missing, not a torch file, holds
    anything but tensors and plain types, or is not a D-DCCCAE checkpoint.
    """
    path = Path(path)
    if path.is_dir():
        raise ModelFileError(f"{path} is a folder, not a checkpoint file")
    if not path.is_file():
        raise ModelFileError(f"{path}: checkpoint missing")
    with path.open("rb") as fh:  # torch.save writes a zip archive; old torch a pickle (0x80 ...)
        head = fh.read(4)
    if not (head.startswith(b"PK\x03\x04") or head[:1] == b"\x80"):
        raise ModelFileError(f"{path}: not a checkpoint (neither a zip nor a pickle archive; "
                             "train writes checkpoint.pt)")
    try:
        with warnings.catch_warnings():  # torch warns about foreign pickle protocols before refusing them
            warnings.simplefilter("ignore")
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises RuntimeError/UnpicklingError/EOFError/zip errors
        raise ModelFileError(f"{path}: {_load_failure(err)}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ModelFileError(f"{path}: not a D-DCCCAE checkpoint")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise ModelFileError(f"{path}: checkpoint version {ckpt.get('version')!r} is not supported "
                             f"(this version reads {CHECKPOINT_VERSION})")
    return ckpt


def _load_failure(err: Exception) -> str:
    """One line for a failed ``torch.load``. Torch's own text runs over several lines and
    suggests ``weights_only=False``, which would run whatever code the file holds: never
    pass that on."""
    text = str(err)
    if "weights_only" in text or "Unsupported global" in text or "Weights only load failed" in text:
        return ("refused: the file holds Python objects other than tensors and plain types, and loading "
                "them could run code (not a checkpoint written by train)")
    first = (text.strip().splitlines() or [""])[0][:120]
    return f"not a readable checkpoint ({type(err).__name__}{': ' + first if first else ''})"


def model_from_checkpoint(ckpt: dict, path: str | Path = "checkpoint") -> GestureModel:
    """Rebuild the torch networks of a checkpoint dict and load their weights."""
    try:
        model = GestureModel(ModelConfig.from_dict(ckpt["config"]["model"]))
        model.load_state_dict(ckpt["state"])
    except (KeyError, RuntimeError, TypeError) as err:
        raise ModelFileError(f"{path}: weights do not fit the stored configuration ({err})") from None
    model.eval()
    return model


def build_model_json(model: GestureModel, ckpt: dict, card: dict | None = None) -> dict:
    """The ``model.json`` dict for a torch model and its checkpoint (see the module doc)."""
    c = model.config
    nets = model.networks()
    wanted = list(CHAINS[c.system]) + (["postfilter_encoder", "postfilter_decoder"] if c.postfilter.enabled else [])
    if c.system == "d-dcccae":
        wanted.append("motion_encoder")  # not run at inference; evaluate's Table 1 correlates f(X) with g(Y)
    norm = ckpt["normalisation"]
    training = {"config": ckpt.get("config", {}).get("train", {}), "data": ckpt.get("data", {}),
                "epochs": ckpt.get("progress", {}).get("epochs", {}),
                "final_losses": ckpt.get("final_losses", {})}
    # The training manifest (takes and seconds trained on; runtime.training_manifest): recorded
    # by train, or derived here for checkpoints written before it was.
    manifest = training_manifest({"training": json_ready(training)})
    if manifest is not None:
        training["manifest"] = manifest
    return json_ready({
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "system": c.system,
        "config": c.to_dict(),
        "speech": {"kind": c.speech_kind, "dim": c.speech_dim, "fps": 20,
                   "normalisation": {"mean": list(norm["speech"]["mean"]), "std": list(norm["speech"]["std"])}},
        "motion": {"joints": list(JOINTS), "dim": MOTION_DIM, "fps": 20,
                   "space": "global joint positions relative to Hips, BVH axes (Y up)",
                   "units": ckpt.get("data", {}).get("units", "corpus units (cm for Trinity and BEAT)"),
                   "normalisation": {"mean": list(norm["motion"]["mean"]), "std": list(norm["motion"]["std"])}},
        "networks": {name: {"sizes": nets[name].sizes, "activation": nets[name].activation} for name in wanted},
        "training": training,
        "metrics": ckpt.get("metrics", {}),
        "card": card if card is not None else ckpt.get("card", {}),
    })


def export_model(checkpoint: str | Path, out_dir: str | Path, *, card: dict | None = None,
                 metrics: dict | None = None) -> Path:
    """Write ``out_dir/model.json`` and ``out_dir/weights.npz`` from a finished checkpoint.

    card / metrics: optional dicts stored in model.json (``card``, ``metrics``), replacing
    the checkpoint's (its card comes from the preset's ``[card]`` table). Returns ``out_dir``.
    """
    ckpt = load_checkpoint(checkpoint)
    progress = ckpt.get("progress")
    if not isinstance(progress, dict) or not isinstance(ckpt.get("normalisation"), dict):
        raise ModelFileError(f"{checkpoint}: not a complete checkpoint (no 'progress' or 'normalisation')")
    if ckpt.get("progress", {}).get("stage") != "done":
        raise ModelFileError(f"{checkpoint}: training has not finished (stage "
                             f"{ckpt.get('progress', {}).get('stage')!r}); resume it before exporting")
    model = model_from_checkpoint(ckpt, checkpoint)
    if metrics is not None:
        ckpt = dict(ckpt, metrics=metrics)
    return write_model(model, ckpt, out_dir, card=card)


def write_model(model: GestureModel, ckpt: dict, out_dir: str | Path, *, card: dict | None = None) -> Path:
    """Write the runtime's files for a torch model.

    ckpt: the checkpoint dict (at least ``normalisation`` {speech, motion} {mean, std} and
    ``config``); provenance, epochs and metrics are copied from it when present.
    """
    meta = build_model_json(model, ckpt, card)
    arrays: dict[str, np.ndarray] = {}
    nets = model.networks()
    for name in meta["networks"]:
        arrays.update(mlp_arrays(name, nets[name]))
    out = check_output_dir(out_dir)
    # Both files complete in temporaries before either replaces what was there.
    with writing(out / WEIGHTS_NPZ) as weights_tmp, writing(out / MODEL_JSON) as meta_tmp:
        with open(weights_tmp, "xb") as fh:
            np.savez_compressed(fh, **arrays)
        meta_tmp.write_text(json.dumps(meta, indent=1) + "\n", encoding="utf-8")
    return out


def torch_model_from_folder(model_dir: str | Path) -> GestureModel:
    """The torch networks of an exported model folder (for parity checks and benchmarks).

    Networks not stored in the folder (the speech decoder, which only training needs) keep
    their random initial weights; everything the runtime runs is loaded.
    """
    model_dir = Path(model_dir)
    meta = read_model_json(model_dir)
    model = GestureModel(ModelConfig.from_dict(meta["config"]))
    arrays = read_weights(model_dir / WEIGHTS_NPZ)
    nets = model.networks()
    with torch.no_grad():
        for name in meta["networks"]:
            for i, layer in enumerate(nets[name].layers):
                layer.weight.copy_(torch.from_numpy(arrays[f"{name}.{i}.kernel"].T.copy()))
                layer.bias.copy_(torch.from_numpy(arrays[f"{name}.{i}.bias"]))
    return model.eval()
