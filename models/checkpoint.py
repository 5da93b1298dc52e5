"""Checkpoint IO: safetensors with the model's card (JSON) in the file's metadata; never pickles.

A card says how to rebuild the model (``arch``, ``model_kwargs``, ``num_classes``, ``in_chans``), its preprocessing
contract and whatever the stage adds (epoch, best metric, training config). ``.pth``/``.pt`` files from elsewhere
are read only through ``torch.load(weights_only=True)``, which refuses pickled code.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save_file
from torch import nn

from ferry.io import atomic_path
from models import registry

CARD_KEY = "ferry_card"


class CheckpointError(ValueError):
    """A checkpoint cannot be read as a ferry model (the message names the file and the problem)."""


def save_model(path: str | Path, model: nn.Module, card: dict[str, Any]) -> Path:
    """Write ``model``'s state_dict and ``card`` atomically to a ``.safetensors`` file."""
    path = Path(path)
    for key in ("arch", "model_kwargs", "num_classes", "in_chans", "preprocessing"):
        if key not in card:
            raise CheckpointError(f"card for {path.name} is missing {key!r}")
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    with atomic_path(path) as tmp:
        save_file(state, str(tmp), metadata={CARD_KEY: json.dumps(card)})
    return path


def read_card(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
    except Exception as e:  # safetensors raises its own error types
        raise CheckpointError(f"{path}: not a readable safetensors file ({e})") from e
    if CARD_KEY not in meta:
        raise CheckpointError(f"{path}: safetensors file has no ferry card; was it written by models.checkpoint?")
    return json.loads(meta[CARD_KEY])


def load_state(path: str | Path) -> dict[str, torch.Tensor]:
    path = Path(path)
    if path.suffix in (".pth", ".pt", ".bin"):
        try:
            obj = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:
            raise CheckpointError(f"{path}: refused by torch.load(weights_only=True) — it carries code or objects, "
                                  f"not only tensors ({type(e).__name__}). Re-save it as a plain state_dict.") from e
        if isinstance(obj, dict) and "state_dict" in obj and isinstance(obj["state_dict"], dict):
            obj = obj["state_dict"]
        if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
            raise CheckpointError(f"{path}: expected a dict of tensors (a state_dict)")
        return obj
    from safetensors.torch import load_file

    return load_file(str(path))


def build_from_card(card: dict[str, Any]) -> nn.Module:
    kwargs = dict(card["model_kwargs"])
    for k, v in list(kwargs.items()):
        if isinstance(v, list):
            kwargs[k] = tuple(v)
    return registry.build(card["arch"], num_classes=card["num_classes"], in_chans=card["in_chans"], **kwargs)


def load_model(path: str | Path) -> tuple[nn.Module, dict[str, Any]]:
    """Rebuild the model described by a ferry checkpoint and load its weights (eval mode)."""
    card = read_card(path)
    if "pruning" in card:  # a pruned net: rebuilt by replaying its recorded pruning on the registry model
        from optimize.prune import load_pruned

        return load_pruned(path)
    model = build_from_card(card)
    missing, unexpected = model.load_state_dict(load_state(path), strict=False)
    if missing or unexpected:
        raise CheckpointError(f"{path}: weights do not fit {card['arch']}: missing {missing[:5]}, "
                              f"unexpected {unexpected[:5]}")
    return model.eval(), card
