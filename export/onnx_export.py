"""Export stage: a ferry torch checkpoint (teacher, student or pruned) → ONNX fp32, checked before it is recorded.

``python -m export.onnx_export --src artifacts/pruned/x.safetensors --out artifacts/onnx [--set parity_n=512]``

The graph has one input ``input`` (N, C, H, W float32, the preprocessing contract's output) and one output
``logits`` (N, num_classes), the batch dimension dynamic. Before the file is moved into ``out_dir`` it passes
``onnx.checker`` and a parity check on real faces through the contract: max |logit difference| between torch and
ONNX Runtime, top-1 agreement, batch-1 vs batch-N consistency, finite outputs, names and shapes. Every violated
check is listed in one :class:`ParityError`. Models whose tensors exceed ``external_data_threshold`` bytes
(protobuf's 2 GB limit by default) keep their weights in ``<file>.onnx.data`` beside the graph.
Metadata props: ``labels`` (JSON list), ``preprocessing`` (the contract, JSON), ``parent_sha256``, ``ferry_name``,
``ferry_stage``.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch
from torch import nn

from ferry import config as cfgio
from ferry.data import SPLITS, load, resolve_data_dir
from ferry.splits import draw_faces
from ferry.hostinfo import hardware
from ferry.io import sha256_file
from ferry.ort import session
from ferry_robot import LABELS
from ferry_robot.preprocess import Preprocess
from models import checkpoint, registry
from models.artifact import Artifact
from models.predict import OnnxPredictor, TorchPredictor

log = logging.getLogger(__name__)

INPUT_NAME = "input"
OUTPUT_NAME = "logits"
TWO_GB = 2 * 1024 ** 3


class ParityError(ValueError):
    """The exported ONNX model does not reproduce the torch model; lists every failed check."""

    def __init__(self, path: str | Path, violations: list[str], report: dict[str, Any]):
        self.violations = list(violations)
        self.report = report
        super().__init__(f"{path}: {len(violations)} parity check(s) failed:\n  - " + "\n  - ".join(violations)
                         + "\n  Try: check that the model is in eval mode and its ops export at this opset; a "
                           "corrupted or mismatched weight shows as a large max |Δlogit|.")


class FaceError(ValueError):
    """No real faces are available for a check (names the source and what to set)."""


# The TorchScript exporter's newest opset in torch 2.14 (the dynamo exporter goes to 23), and one the robot's
# onnxruntime on Python 3.8 (1.19) runs.
MAX_OPSET = 20


@dataclass(frozen=True)
class ExportConfig:
    name: str = ""  # output name; "" = the source artifact's name
    opset: int = 17
    dynamo: bool = False  # False = the TorchScript exporter (works for ConvNeXt on this machine)
    parity_n: int = 256  # real faces for the parity check
    parity_source: str = ""  # FER2013 folder/CSV for the faces; "" = $FER2013_DIR
    parity_split: str = "Training"  # faces from this split (any real faces; labels are not used)
    atol: float = 1e-4  # max |torch logit - ORT logit| allowed
    min_agreement: float = 0.999  # top-1 agreement between torch and ORT
    external_data_threshold: int = TWO_GB  # bytes of tensors above which weights go to <file>.onnx.data

    def __post_init__(self) -> None:
        errs = []
        if not 17 <= self.opset <= MAX_OPSET:
            errs.append(f"opset must be >= 17 and <= {MAX_OPSET}, got {self.opset}")
        if self.parity_n < 2:
            errs.append(f"parity_n must be >= 2 (a batch-N run checks the dynamic batch), got {self.parity_n}")
        if self.parity_split not in SPLITS:
            errs.append(f"parity_split must be one of {list(SPLITS)}, got {self.parity_split!r}")
        if not self.atol > 0:
            errs.append(f"atol must be > 0, got {self.atol}")
        if not 0 < self.min_agreement <= 1:
            errs.append(f"min_agreement must be in (0, 1], got {self.min_agreement}")
        if self.external_data_threshold < 0:
            errs.append(f"external_data_threshold must be >= 0, got {self.external_data_threshold}")
        if errs:
            raise ValueError("ExportConfig: " + "; ".join(errs))


# ------------------------------------------------------------------------------------------------ shared helpers
def real_faces(source: str, split: str, n: int, seed: int = 0, exclude: np.ndarray | None = None) -> np.ndarray:
    """``n`` uint8 FER2013 faces (N, 48, 48) from ``split``, drawn without replacement by ``seed``
    (``exclude``: indices into the split to skip, e.g. the calibration faces)."""
    path = resolve_data_dir(source or None)
    if path is None:
        raise FaceError("no FER2013 source for real faces: set FER2013_DIR (e.g. ../shared/data/fer2013) or the "
                        "stage's *_source key, or pass faces explicitly")
    data = load(path).split(split)
    if len(data) == 0:
        raise FaceError(f"{path}: split {split!r} has no images")
    return draw_faces(data.images, n, seed, exclude)


def tensor_bytes(model: onnx.ModelProto) -> int:
    """Bytes held by the graph's initializers (what decides external data)."""
    total = 0
    for t in model.graph.initializer:
        if t.raw_data:
            total += len(t.raw_data)
        else:
            n = int(np.prod(t.dims)) if t.dims else 1
            total += n * np.dtype(onnx.helper.tensor_dtype_to_np_dtype(t.data_type)).itemsize
    return total


def set_metadata(model: onnx.ModelProto, props: dict[str, str]) -> None:
    """Set (replace) metadata props on ``model``."""
    keep = [p for p in model.metadata_props if p.key not in props]
    del model.metadata_props[:]
    model.metadata_props.extend(keep)
    for k, v in props.items():
        model.metadata_props.add(key=k, value=str(v))


def read_metadata(path: str | Path) -> dict[str, str]:
    m = onnx.load(str(path), load_external_data=False)
    return {p.key: p.value for p in m.metadata_props}


def save_onnx(model: onnx.ModelProto, dest: Path, external_threshold: int) -> dict[str, Any]:
    """Write ``model`` to ``dest`` (and ``dest.data`` when its tensors exceed the threshold) atomically: both are
    written in a temporary folder beside ``dest``, the data file is moved first, the graph last."""
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    external = tensor_bytes(model) > external_threshold
    data_name = dest.name + ".data"
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{dest.name}-", dir=dest.parent))
    try:
        if external:
            onnx.save_model(model, str(tmp / dest.name), save_as_external_data=True, all_tensors_to_one_file=True,
                            location=data_name, size_threshold=0)
        else:
            onnx.save_model(model, str(tmp / dest.name))
        onnx.checker.check_model(str(tmp / dest.name), full_check=False)
        stale = dest.parent / data_name
        if external:
            os.replace(tmp / data_name, stale)
        elif stale.exists():
            stale.unlink()  # an old external-data file would mislead readers
        os.replace(tmp / dest.name, dest)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    out = {"external_data": external, "file_bytes": dest.stat().st_size}
    if external:
        out["external_data_file"] = data_name
        out["external_data_bytes"] = (dest.parent / data_name).stat().st_size
        out["external_data_sha256"] = sha256_file(dest.parent / data_name)
    out["total_bytes"] = out["file_bytes"] + out.get("external_data_bytes", 0)
    return out


# ------------------------------------------------------------------------------------------------ export + parity
def torch_to_onnx(model: nn.Module, pre: Preprocess, path: Path, opset: int = 17, dynamo: bool = False) -> None:
    """Raw export (no metadata, no checks) to ``path``; the batch dimension is dynamic."""
    model = model.eval().to(memory_format=torch.contiguous_format)
    example = torch.zeros(2, pre.channels, *pre.size)  # batch 2: the dynamo exporter specialises a batch of 1
    kw: dict[str, Any] = dict(input_names=[INPUT_NAME], output_names=[OUTPUT_NAME], opset_version=opset)
    if dynamo:
        kw["dynamic_shapes"] = ({0: torch.export.Dim("batch")},)
    else:
        kw["dynamic_axes"] = {INPUT_NAME: {0: "batch"}, OUTPUT_NAME: {0: "batch"}}
        kw["do_constant_folding"] = True
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # the TorchScript exporter is deprecated, not broken
        torch.onnx.export(model, (example,), str(path), dynamo=dynamo, **kw)


def check_parity(model: nn.Module, onnx_path: str | Path, pre: Preprocess, x: np.ndarray, atol: float = 1e-4,
                 min_agreement: float = 0.999) -> dict[str, Any]:
    """Compare torch and ONNX Runtime (``models.predict``'s two predictors) on the same normalised float32 inputs
    ``x`` (N, C, H, W); raise :class:`ParityError` listing every failed check, else return the report."""
    sess = session(onnx_path)
    v: list[str] = []
    ins, outs = sess.get_inputs(), sess.get_outputs()
    if [i.name for i in ins] != [INPUT_NAME]:
        v.append(f"inputs are {[i.name for i in ins]}, expected [{INPUT_NAME!r}]")
    if [o.name for o in outs] != [OUTPUT_NAME]:
        v.append(f"outputs are {[o.name for o in outs]}, expected [{OUTPUT_NAME!r}]")
    if ins and not isinstance(ins[0].shape[0], str):
        v.append(f"batch dimension of {ins[0].name} is fixed ({ins[0].shape[0]}), expected dynamic")
    if v:
        raise ParityError(onnx_path, v, {})
    runtime = OnnxPredictor(onnx_path, pre, session=sess)
    ref = TorchPredictor(model, pre).batch_scores(x)
    got = runtime.batch_scores(x)
    one = runtime.scores(x[:1])
    report: dict[str, Any] = {"n": int(len(x)), "atol": atol, "min_agreement": min_agreement}
    if got.shape != ref.shape:
        v.append(f"ONNX output shape {got.shape} != torch {ref.shape}")
        raise ParityError(onnx_path, v, report)
    finite = bool(np.isfinite(got).all())
    diff = np.abs(got.astype(np.float64) - ref)
    report["max_abs_diff"] = float(np.nanmax(diff)) if diff.size else 0.0
    report["mean_abs_diff"] = float(np.nanmean(diff)) if diff.size else 0.0
    report["top1_agreement"] = float((got.argmax(1) == ref.argmax(1)).mean())
    report["batch1_max_abs_diff"] = float(np.abs(one - got[:1]).max())
    report["finite"] = finite
    if not finite:
        v.append(f"ONNX logits contain {int((~np.isfinite(got)).sum())} non-finite values")
    if not report["max_abs_diff"] <= atol:
        worst = int(np.nanargmax(diff.max(1)))
        v.append(f"max |logit diff| {report['max_abs_diff']:.3g} > atol {atol:g} (worst face #{worst})")
    if report["top1_agreement"] < min_agreement:
        v.append(f"top-1 agreement {report['top1_agreement']:.4f} < {min_agreement:.4f} "
                 f"({int((got.argmax(1) != ref.argmax(1)).sum())} of {len(x)} faces differ)")
    if not report["batch1_max_abs_diff"] <= atol:
        v.append(f"batch-1 and batch-{len(x)} logits differ by {report['batch1_max_abs_diff']:.3g} > {atol:g}")
    if v:
        raise ParityError(onnx_path, v, report)
    return report


def export(src: Artifact, cfg: ExportConfig, out_dir: str | Path, *, faces: np.ndarray | None = None) -> Artifact:
    """Export ``src`` to ONNX fp32 in ``out_dir``, checked (checker + parity on real faces); returns its Artifact.

    ``faces``: uint8 crops (N, h, w) for the parity check; default: ``parity_n`` FER2013 faces."""
    out_dir = Path(out_dir)
    model, card = checkpoint.load_model(src.path)
    pre = Preprocess.from_dict(card["preprocessing"])
    labels = list(card.get("labels", LABELS))
    if faces is None:
        faces = real_faces(cfg.parity_source, cfg.parity_split, cfg.parity_n)
    x = pre(list(faces))
    name = cfg.name or src.name
    dest = out_dir / f"{name}.onnx"
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".tmp-export-", dir=out_dir))
    try:
        raw = tmp / "raw.onnx"
        torch_to_onnx(model, pre, raw, cfg.opset, cfg.dynamo)
        m = onnx.load(str(raw))  # loads external tensors too, if torch wrote any
        set_metadata(m, {"labels": json.dumps(labels), "preprocessing": json.dumps(pre.to_dict()),
                         "parent_sha256": src.sha256, "ferry_name": name, "ferry_stage": "onnx"})
        m.doc_string = f"ferry {name}: {card['arch']} ({src.stage}), logits over {labels}"
        staged = tmp / "staged" / dest.name
        save_info = save_onnx(m, staged, cfg.external_data_threshold)
        parity = check_parity(model, staged, pre, x, cfg.atol, cfg.min_agreement)
        save_info = save_onnx(onnx.load(str(staged)), dest, cfg.external_data_threshold)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    shape = (1, pre.channels, *pre.size)
    metrics = {"params": registry.count_params(model), "macs": registry.count_macs(model, shape),
               **save_info, "opset": cfg.opset, "parity": parity,
               "agreement_with_parent": parity["top1_agreement"], "max_abs_diff_vs_parent": parity["max_abs_diff"],
               "source_stage": src.stage, "arch": card["arch"], "hardware": hardware()}
    art = Artifact.create(name=name, stage="onnx", path=dest, config=asdict(cfg), preprocessing=pre.to_dict(),
                          parent=src, metrics=metrics)
    art.save()
    log.info("export: %s → %s (%.2f MB%s), parity on %d faces: max |Δlogit| %.2e, top-1 agreement %.4f",
             src.name, dest, save_info["total_bytes"] / 1e6, ", external data" if save_info["external_data"] else "",
             parity["n"], parity["max_abs_diff"], parity["top1_agreement"])
    return art


# ------------------------------------------------------------------------------------------------ CLI
def main(argv: list[str] | None = None) -> int:
    return cfgio.stage_main(
        ExportConfig, export, argv, prog="ferry-export", description="Export a ferry checkpoint to ONNX (checked).",
        out="artifacts/onnx", load=Artifact.load,
        inputs=[cfgio.Input("--src", "checkpoint (or its .artifact.json) to export")],
        config_help="TOML with ExportConfig keys", set_example="opset=18",
        errors=(ParityError, FaceError, checkpoint.CheckpointError),
        summary=lambda art: {"artifact": str(art.record_path), "total_bytes": art.metrics["total_bytes"],
                             "parity": art.metrics["parity"]})


if __name__ == "__main__":
    raise SystemExit(main())
