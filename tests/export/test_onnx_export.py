"""Export stage: torch → ONNX passes checker and parity, fails loudly (every check listed) on a corrupted weight,
writes external data above the threshold, and carries labels / contract / parent sha256 as metadata props."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
from onnx import numpy_helper

from ferry_robot import LABELS
from export import onnx_export as E
from models.artifact import Artifact
from models.checkpoint import load_model
from models.predict import OnnxPredictor
from compress_helpers import PRE, faces, tiny_artifact


@pytest.fixture(scope="module")
def src(tmp_path_factory):
    return tiny_artifact(tmp_path_factory.mktemp("src"), widths=(8, 16), depth=1, steps=30)


@pytest.fixture(scope="module")
def crops():
    return faces(48, seed=3)[0]


@pytest.fixture(scope="module")
def exported(src, crops, tmp_path_factory):
    return E.export(src, E.ExportConfig(parity_n=48), tmp_path_factory.mktemp("onnx"), faces=crops)


def test_export_passes_parity_and_records_lineage(exported, src):
    art = exported
    assert art.stage == "onnx" and art.parent_sha256 == src.sha256
    p = art.metrics["parity"]
    assert p["n"] == 48 and p["max_abs_diff"] < 1e-4 and p["top1_agreement"] == 1.0
    assert art.metrics["agreement_with_parent"] == 1.0 and not art.metrics["external_data"]
    assert art.metrics["params"] == src.metrics["params"] and art.metrics["file_bytes"] > 0
    assert Artifact.load(art.path).sha256 == art.sha256
    m = onnx.load(str(art.path))
    onnx.checker.check_model(m)
    assert m.opset_import[0].version >= 17
    assert [i.name for i in m.graph.input] == ["input"] and [o.name for o in m.graph.output] == ["logits"]
    assert m.graph.input[0].type.tensor_type.shape.dim[0].dim_param  # dynamic batch


def test_metadata_props_read_back(exported, src):
    props = {p.key: p.value for p in onnx.load(str(exported.path)).metadata_props}
    assert json.loads(props["labels"]) == list(LABELS)
    assert json.loads(props["preprocessing"]) == PRE.to_dict()
    assert props["parent_sha256"] == src.sha256 and props["ferry_stage"] == "onnx"


def test_dynamic_batch_runs(exported, crops):
    runtime = OnnxPredictor(exported.path, PRE)
    for n in (1, 3, 7):
        assert runtime.scores(PRE(list(crops[:n]))).shape == (n, 7)


def test_parity_fails_loudly_on_a_corrupted_weight(exported, src, crops, tmp_path):
    m = onnx.load(str(exported.path))
    init = max(m.graph.initializer, key=lambda t: int(np.prod(t.dims)))  # the largest conv weight
    w = numpy_helper.to_array(init).copy()
    w *= -3.0
    init.CopyFrom(numpy_helper.from_array(w, init.name))
    bad = tmp_path / "corrupt.onnx"
    onnx.save(m, str(bad))
    model, _ = load_model(src.path)
    with pytest.raises(E.ParityError) as e:
        E.check_parity(model, bad, PRE, PRE(list(crops)))
    msg = str(e.value)
    assert "max |logit diff|" in msg and "top-1 agreement" in msg  # every failed check, in one error
    assert len(e.value.violations) >= 2 and e.value.report["max_abs_diff"] > 1e-2


def test_external_data_path(src, crops, tmp_path):
    art = E.export(src, E.ExportConfig(name="ext", parity_n=8, external_data_threshold=1024), tmp_path,
                   faces=crops[:8])
    data = tmp_path / "ext.onnx.data"
    assert art.metrics["external_data"] and data.exists() and art.metrics["external_data_file"] == data.name
    assert art.metrics["file_bytes"] < data.stat().st_size  # the graph file no longer holds the weights
    assert art.metrics["total_bytes"] == art.path.stat().st_size + data.stat().st_size
    graph_only = onnx.load(str(art.path), load_external_data=False)
    assert any(t.data_location == onnx.TensorProto.EXTERNAL for t in graph_only.graph.initializer)
    assert E.read_metadata(art.path)["parent_sha256"] == src.sha256
    out = OnnxPredictor(art.path, PRE).batch_scores(PRE(list(crops[:4])))  # ORT finds the data file beside the graph
    assert out.shape == (4, 7) and art.metrics["parity"]["max_abs_diff"] < 1e-4
    # re-exporting below the threshold removes the stale data file
    E.export(src, E.ExportConfig(name="ext", parity_n=8), tmp_path, faces=crops[:8])
    assert not data.exists()


def test_the_robot_refuses_a_model_with_external_data_wherever_it_runs(src, crops, tmp_path, monkeypatch):
    """A model whose weights sit in an external data file (covered by no sha256 of a bundle) never loads in the
    robot's classifier, also when the working directory holds the data file (onnxruntime would find it there)."""
    from ferry_robot import onnxfile
    from ferry_robot.classifier import Classifier, ClassifierError

    art = E.export(src, E.ExportConfig(name="ext", parity_n=8, external_data_threshold=1024), tmp_path,
                   faces=crops[:8])
    external = onnxfile.external_tensors(art.path.read_bytes())
    graph_only = onnx.load(str(art.path), load_external_data=False)
    assert sorted(external) == sorted(t.name for t in graph_only.graph.initializer
                                      if t.data_location == onnx.TensorProto.EXTERNAL) and external
    for cwd in (tmp_path, tmp_path.parent):
        monkeypatch.chdir(cwd)
        with pytest.raises(ClassifierError, match="external data files, which no sha256"):
            Classifier(str(art.path), LABELS)
    whole = E.export(src, E.ExportConfig(name="whole", parity_n=8), tmp_path / "w", faces=crops[:8])
    assert onnxfile.external_tensors(whole.path.read_bytes()) == []
    assert Classifier(str(whole.path), LABELS).session is not None


def test_config_validation_lists_every_problem():
    with pytest.raises(ValueError) as e:
        E.ExportConfig(opset=13, parity_n=1, atol=0, parity_split="Val")
    for part in ("opset", "parity_n", "atol", "parity_split"):
        assert part in str(e.value)


def test_parity_on_real_faces(fer2013_data, src, tmp_path):
    real = fer2013_data.split("Training").images[:64]
    art = E.export(src, E.ExportConfig(parity_n=64), tmp_path, faces=real)
    assert art.metrics["parity"]["top1_agreement"] >= 0.999
