"""Checkpoint IO: safetensors with the model's card (JSON) in the file's metadata; never pickles.

A card says how to rebuild the model (``arch``, ``model_kwargs``, ``num_classes``, ``in_chans``), its preprocessing
contract and whatever the stage adds (epoch, best metric, training config). ``.pth``/``.pt`` files from elsewhere
are read only through ``torch.load(weights_only=True)``, which refuses pickled code.

A pruned network's card also holds its Torch-Pruning *pruning history* (``card["pruning"]``: root module, in/out,
channel indices, as JSON); :func:`load_model` rebuilds the registry architecture and replays that history on it
before loading the weights, so every checkpoint, pruned or not, loads the same way (``optimize.prune`` writes it).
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
PRUNING_KEY = "pruning"  # card key holding the replayable pruning record
PRUNING_FORMAT = "ferry.pruning/1"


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


def layer_widths(model: nn.Module) -> dict[str, int]:
    """Output width of every conv/linear layer, by module name (what a pruning record holds and replay checks)."""
    return {n: (m.out_channels if isinstance(m, nn.Conv2d) else m.out_features)
            for n, m in model.named_modules() if isinstance(m, (nn.Conv2d, nn.Linear))}


def history_json(history: list) -> list[list]:
    """A Torch-Pruning history ``[(module name, is_out, indices), ...]`` as plain JSON lists."""
    return [[str(n), bool(out), [int(i) for i in idx]] for n, out, idx in history]


def replay_pruning(model: nn.Module, record: dict[str, Any], where: str) -> nn.Module:
    """Apply a card's pruning ``record`` to the unpruned ``model`` in place; the widths must come out as recorded."""
    import torch_pruning as tp

    if record.get("format") != PRUNING_FORMAT:
        raise CheckpointError(f"{where}: pruning record format {record.get('format')!r}, expected "
                              f"{PRUNING_FORMAT!r}")
    example = torch.zeros(record["example_input_shape"])
    model.eval()
    dg = tp.DependencyGraph().build_dependency(model, example_inputs=example)
    dg.load_pruning_history([list(h) for h in record["history"]])
    got = layer_widths(model)
    bad = [f"{k}: replayed {got.get(k)} != recorded {v}" for k, v in record["widths"].items() if got.get(k) != v]
    if bad:
        raise CheckpointError(f"{where}: replaying the pruning history gave other widths ({len(bad)} layers): "
                              + "; ".join(bad[:8]) + " — was the architecture or Torch-Pruning version changed?")
    return model


def load_model(path: str | Path) -> tuple[nn.Module, dict[str, Any]]:
    """Rebuild the model described by a ferry checkpoint (replaying its pruning history, if the card has one) and
    load its weights strictly. Returns (model in eval mode, card)."""
    card = read_card(path)
    model = build_from_card(card)
    what = card["arch"]
    if PRUNING_KEY in card:
        replay_pruning(model, card[PRUNING_KEY], str(path))
        what = f"the replayed pruned {card['arch']}"
    try:
        missing, unexpected = model.load_state_dict(load_state(path), strict=False)
    except RuntimeError as e:  # a tensor of another shape
        raise CheckpointError(f"{path}: weights do not fit {what}: {e}") from e
    if missing or unexpected:
        raise CheckpointError(f"{path}: weights do not fit {what}: missing {missing[:5]}, "
                              f"unexpected {unexpected[:5]}")
    return model.eval(), card
