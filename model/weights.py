"""Checkpoints: ``name.safetensors`` + ``name.json``, checked against a recorded sha256.

Data form: the JSON holds ``class`` (a name in :data:`REGISTRY`), ``args`` (its
constructor's keyword arguments), ``sha256`` (of the safetensors file) and free
metadata (resolution, training data, steps, hardware). Loading rebuilds the model by
name from its config and refuses — with a :class:`TriflowError` — a missing file, a
checksum that does not match, a file safetensors cannot parse, or an unknown class.
Nothing is ever unpickled. Importing this module needs no torch: the checks
(:func:`checked_files`) serve the torch loader here and the numpy runtime
(:mod:`.runtime`) alike.
"""

from __future__ import annotations

import hashlib
import json
import os

from ..errors import TriflowError

#: Model classes that checkpoints may name; networks register themselves here.
REGISTRY: dict[str, type] = {}


def register(cls):
    """Class decorator: make ``cls`` loadable by its name."""
    REGISTRY[cls.__name__] = cls
    return cls


def sha256_file(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save(model, directory: str, name: str, args: dict, **meta) -> str:
    """Write ``directory/name.safetensors`` and ``name.json`` of a torch ``model``; returns
    the sha256."""
    from safetensors.torch import save_file

    cls = type(model).__name__
    if REGISTRY.get(cls) is not type(model):
        raise TriflowError(f"{cls} is not a registered model class")
    os.makedirs(directory, exist_ok=True)
    st = os.path.join(directory, f"{name}.safetensors")
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    save_file(state, st)
    digest = sha256_file(st)
    with open(os.path.join(directory, f"{name}.json"), "w") as fh:
        json.dump({"class": cls, "args": args, "sha256": digest, **meta}, fh, indent=2, sort_keys=True)
    return digest


def checked_files(directory: str, name: str) -> tuple[dict, str]:
    """``(config, safetensors path)`` of checkpoint ``name`` once its file matches the
    recorded sha256; a :class:`TriflowError` for a missing or unreadable pair or a
    mismatch."""
    js = os.path.join(directory, f"{name}.json")
    st = os.path.join(directory, f"{name}.safetensors")
    if not (os.path.isfile(js) and os.path.isfile(st)):
        raise TriflowError(f"model '{name}' not found in {directory} (need {name}.json and {name}.safetensors)")
    try:
        with open(js) as fh:
            cfg = json.load(fh)
        want = cfg["sha256"]
        if not (isinstance(cfg["class"], str) and isinstance(cfg["args"], dict)):
            raise TypeError("class must be a name and args an object")
    except (ValueError, KeyError, TypeError) as exc:
        raise TriflowError(f"model '{name}': unreadable config {js} ({exc})") from None
    got = sha256_file(st)
    if got != want:
        raise TriflowError(f"model '{name}': {st} does not match its recorded sha256 "
                           f"(expected {want[:12]}…, got {got[:12]}…); refusing to load it")
    return cfg, st


def load(directory: str, name: str, device="cpu"):
    """Rebuild and load a torch checkpoint after checking its sha256. Returns (model, config)."""
    cfg, st = checked_files(directory, name)
    return build(name, cfg, st, device), cfg


def build(name: str, cfg: dict, st: str, device="cpu"):
    """The torch model of checkpoint ``name`` from its config and safetensors file, both
    already checked (:func:`checked_files`)."""
    from safetensors.torch import load_file

    cls_name, args = cfg["class"], cfg["args"]
    cls = REGISTRY.get(cls_name)
    if cls is None:
        raise TriflowError(f"model '{name}': unknown model class {cls_name!r}")
    try:
        state = load_file(st, device=str(device))
    except Exception as exc:  # safetensors raises its own error types for broken files
        raise TriflowError(f"model '{name}': cannot read {st} ({exc})") from None
    model = cls(**args)
    try:
        missing, unexpected = model.load_state_dict(state, strict=False)
    except RuntimeError as exc:  # shape mismatches
        raise TriflowError(f"model '{name}': weights do not fit {cls_name}({args}): "
                           f"{str(exc).splitlines()[-1].strip()}") from None
    if missing or unexpected:
        raise TriflowError(f"model '{name}': weights do not fit {cls_name}({args}) "
                           f"(missing {list(missing)[:3]}, unexpected {list(unexpected)[:3]})")
    return model.to(device).eval()
