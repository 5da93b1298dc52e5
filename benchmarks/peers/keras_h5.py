"""A Keras 2 HDF5 model read with h5py and rebuilt as an ONNX graph (no TensorFlow, no Keras).

``read_h5(path_or_file)`` returns a :class:`KerasModel`: the functional graph from the file's ``model_config``
attribute and every layer's weights from ``model_weights/<layer>/`` (in the order of the group's ``weight_names``).
``to_onnx(model)`` rebuilds it as an ONNX graph (opset 17, NCHW float32 input ``input`` of shape (N, C, H, W), the
output layer's tensor as output), for the layer types the mini-Xception family uses:

=======================  ======================================================================================
Keras layer              ONNX
=======================  ======================================================================================
InputLayer               the graph input, channels_last (H, W, C) read as NCHW (C, H, W)
Conv2D                   Conv (kernel HWIO -> OIHW), + bias, + activation
DepthwiseConv2D          Conv with group = C (kernel HW,C,M -> C*M,1,H,W, output channel c*M + m as in TF)
SeparableConv2D          depthwise Conv (the layer's strides, padding, dilation) -> 1x1 pointwise Conv (+ bias)
BatchNormalization       BatchNormalization (inference: moving mean/variance, the layer's epsilon)
Activation               Relu / Softmax (over channels) / Sigmoid / Tanh / Identity for "linear"
MaxPooling2D             MaxPool (padded cells never win, as in TF)
AveragePooling2D         AveragePool, count_include_pad = 0 (TF averages over the valid cells only)
Add                      Sum
GlobalAveragePooling2D   GlobalAveragePool -> Flatten (unless keepdims)
Dropout                  Identity (inference)
=======================  ======================================================================================

``padding="same"`` is TensorFlow's: ``out = ceil(in / stride)``, total padding ``max((out - 1) * stride +
(k - 1) * dilation + 1 - in, 0)`` with the odd cell at the bottom/right; ONNX's explicit ``pads`` carry that
asymmetry (``auto_pad=SAME_UPPER`` would too, but explicit pads keep the graph free of deprecated attributes).
Spatial shapes are propagated from the input layer's ``batch_input_shape``, so every pad is a constant.

Anything else (Dense, Flatten before Dense, shared layers, channels_first, Keras 3 files) raises one
:class:`KerasPortError` that lists every layer it cannot port.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

OPSET = 17
IR_VERSION = 8  # the lowest IR that carries opset 17: loadable by every onnxruntime that runs opset 17
INPUT_NAME = "input"
ACTIVATIONS = {"relu": "Relu", "softmax": "Softmax", "sigmoid": "Sigmoid", "tanh": "Tanh", "linear": "Identity"}
SUPPORTED = ("InputLayer", "Conv2D", "DepthwiseConv2D", "SeparableConv2D", "BatchNormalization", "Activation",
             "MaxPooling2D", "AveragePooling2D", "Add", "GlobalAveragePooling2D", "Dropout")


class KerasPortError(ValueError):
    """The HDF5 file is not a Keras 2 functional model this port can rebuild; the message lists every reason."""


@dataclass(frozen=True)
class KerasLayer:
    name: str
    class_name: str
    config: dict[str, Any]
    inbound: tuple[str, ...]  # names of the layers whose outputs feed this one
    weights: dict[str, np.ndarray]  # short name ("kernel", "gamma", ...) -> array, as stored (TF layouts)


@dataclass(frozen=True)
class KerasModel:
    name: str
    layers: tuple[KerasLayer, ...]  # in the config's order (topological for a Keras 2 functional model)
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    keras_version: str
    backend: str

    def layer(self, name: str) -> KerasLayer:
        for layer in self.layers:
            if layer.name == name:
                return layer
        raise KeyError(name)

    @property
    def num_weights(self) -> int:
        """Every stored weight, BatchNorm's moving statistics included (Keras's "Total params")."""
        return int(sum(w.size for layer in self.layers for w in layer.weights.values()))


# ---------------------------------------------------------------------------------------------------------- read
def _text(v: Any) -> str:
    return v.decode("utf-8") if isinstance(v, (bytes, np.bytes_)) else str(v)


def _inbound(layer_cfg: dict[str, Any]) -> tuple[str, ...]:
    nodes = layer_cfg.get("inbound_nodes") or []
    if not nodes:
        return ()
    if len(nodes) > 1:
        raise KerasPortError(f"layer {layer_cfg.get('name')!r} is shared ({len(nodes)} call sites); not supported")
    node = nodes[0]
    if isinstance(node, dict):  # Keras 3 writes {"args": ..., "kwargs": ...}
        raise KerasPortError("this file is in the Keras 3 format; the port reads Keras 2 HDF5 files")
    return tuple(str(t[0]) for t in node)


def read_h5(source: str | Path | BinaryIO) -> KerasModel:
    """The graph and weights of a Keras 2 HDF5 model file (a path or a binary file object)."""
    try:
        import h5py
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise KerasPortError("reading Keras HDF5 files needs h5py: pip install 'h5py>=3' (the bench group)") from e
    where = str(source) if isinstance(source, (str, Path)) else getattr(source, "name", "<file object>")
    with h5py.File(source, "r") as f:
        if "model_config" not in f.attrs:
            raise KerasPortError(f"{where}: no model_config attribute; a weights-only file (save_weights) carries "
                                 f"no graph to rebuild — save the whole model (model.save) instead")
        cfg = json.loads(_text(f.attrs["model_config"]))
        if cfg.get("class_name") not in ("Model", "Functional"):
            raise KerasPortError(f"{where}: a {cfg.get('class_name')!r} model; the port reads functional models "
                                 f"(class_name Model or Functional)")
        c = cfg["config"]
        mw = f["model_weights"] if "model_weights" in f else f
        layers = []
        for lc in c["layers"]:
            name = lc.get("name") or lc["config"]["name"]
            weights: dict[str, np.ndarray] = {}
            if name in mw:
                g = mw[name]
                for wn in g.attrs.get("weight_names", []):
                    wn = _text(wn)
                    short = wn.split("/")[-1].split(":")[0]
                    weights[short] = np.asarray(g[wn], dtype=np.float32)
            layers.append(KerasLayer(name, lc["class_name"], dict(lc["config"]), _inbound(lc), weights))
        return KerasModel(
            name=str(c.get("name", "model")), layers=tuple(layers),
            inputs=tuple(str(t[0]) for t in c.get("input_layers", [])),
            outputs=tuple(str(t[0]) for t in c.get("output_layers", [])),
            keras_version=_text(f.attrs.get("keras_version", "unknown")),
            backend=_text(f.attrs.get("backend", "unknown")),
        )


# ---------------------------------------------------------------------------------------------------------- shapes
def _pair(v: Any) -> tuple[int, int]:
    if isinstance(v, (list, tuple)):
        return int(v[0]), int(v[1])
    return int(v), int(v)


def tf_pads(size: int, k: int, stride: int, dilation: int, padding: str) -> tuple[int, int, int]:
    """(pad_before, pad_after, out) along one spatial axis, as TensorFlow computes them."""
    eff = (k - 1) * dilation + 1
    if padding == "valid":
        out = (size - eff) // stride + 1
        if out < 1:
            raise KerasPortError(f"a {k}-wide window (dilation {dilation}) does not fit an input of {size}")
        return 0, 0, out
    if padding == "same":
        out = math.ceil(size / stride)
        total = max((out - 1) * stride + eff - size, 0)
        return total // 2, total - total // 2, out
    raise KerasPortError(f"padding {padding!r} is not 'valid' or 'same'")


def _spatial(shape: tuple[int, ...], k: tuple[int, int], s: tuple[int, int], d: tuple[int, int],
             padding: str) -> tuple[list[int], tuple[int, int]]:
    """ONNX pads [top, left, bottom, right] and the output (h, w) of a window over a (C, H, W) tensor."""
    t, b, oh = tf_pads(shape[1], k[0], s[0], d[0], padding)
    lft, r, ow = tf_pads(shape[2], k[1], s[1], d[1], padding)
    return [t, lft, b, r], (oh, ow)


# ---------------------------------------------------------------------------------------------------------- build
class _Graph:
    def __init__(self) -> None:
        self.nodes: list[Any] = []
        self.inits: list[Any] = []
        self.shapes: dict[str, tuple[int, ...]] = {}  # tensor -> shape without the batch axis (NCHW: C, H, W)

    def const(self, name: str, arr: np.ndarray) -> str:
        from onnx import numpy_helper

        self.inits.append(numpy_helper.from_array(np.ascontiguousarray(arr, dtype=np.float32), name))
        return name

    def node(self, op: str, inputs: list[str], output: str, shape: tuple[int, ...], **attrs: Any) -> str:
        from onnx import helper

        self.nodes.append(helper.make_node(op, inputs, [output], name=output, **attrs))
        self.shapes[output] = shape
        return output

    def activation(self, x: str, act: str, out: str) -> str:
        op = ACTIVATIONS[act]
        if op == "Identity":
            return self.node("Identity", [x], out, self.shapes[x])
        if op == "Softmax":
            return self.node("Softmax", [x], out, self.shapes[x], axis=1)  # channels, as Keras's axis=-1
        return self.node(op, [x], out, self.shapes[x])


def _check(model: KerasModel) -> None:
    """Every reason the model cannot be ported, in one error."""
    problems = []
    names = {layer.name for layer in model.layers}
    for layer in model.layers:
        c = layer.config
        where = f"layer {layer.name!r} ({layer.class_name})"
        if layer.class_name not in SUPPORTED:
            problems.append(f"{where}: not supported (supported: {', '.join(SUPPORTED)})")
        if c.get("data_format", "channels_last") not in (None, "channels_last"):
            problems.append(f"{where}: data_format {c['data_format']!r}; only channels_last is read")
        act = c.get("activation")
        if act is not None and act not in ACTIVATIONS:
            problems.append(f"{where}: activation {act!r} (supported: {sorted(ACTIVATIONS)})")
        missing = [i for i in layer.inbound if i not in names]
        if missing:
            problems.append(f"{where}: inputs {missing} are not layers of the model")
        need = {"Conv2D": ["kernel"] + (["bias"] if c.get("use_bias", True) else []),
                "DepthwiseConv2D": ["depthwise_kernel"] + (["bias"] if c.get("use_bias", True) else []),
                "SeparableConv2D": ["depthwise_kernel", "pointwise_kernel"] + (["bias"] if c.get("use_bias", True)
                                                                                else []),
                "BatchNormalization": ["moving_mean", "moving_variance"] + (["gamma"] if c.get("scale", True)
                                                                              else []) +
                                      (["beta"] if c.get("center", True) else [])}.get(layer.class_name, [])
        absent = [w for w in need if w not in layer.weights]
        if absent:
            problems.append(f"{where}: weights {absent} are missing from model_weights/{layer.name}")
    if len(model.inputs) != 1 or len(model.outputs) != 1:
        problems.append(f"the port handles one input and one output, got inputs {list(model.inputs)} and outputs "
                        f"{list(model.outputs)}")
    if problems:
        raise KerasPortError(f"cannot port Keras model {model.name!r}:\n  - " + "\n  - ".join(problems))


def _dw_kernel(k: np.ndarray) -> np.ndarray:
    """Depthwise kernel (kh, kw, C, M) -> ONNX grouped-conv weight (C*M, 1, kh, kw), channel c*M + m."""
    kh, kw, c, m = k.shape
    return k.transpose(2, 3, 0, 1).reshape(c * m, 1, kh, kw)


def _conv(g: _Graph, x: str, w: np.ndarray, bias: np.ndarray | None, out: str, *, strides: tuple[int, int],
          dilations: tuple[int, int], padding: str, group: int = 1) -> str:
    k = (int(w.shape[2]), int(w.shape[3]))
    pads, (oh, ow) = _spatial(g.shapes[x], k, strides, dilations, padding)
    inputs = [x, g.const(out + ".weight", w)]
    if bias is not None:
        inputs.append(g.const(out + ".bias", bias))
    return g.node("Conv", inputs, out, (int(w.shape[0]), oh, ow), kernel_shape=list(k), strides=list(strides),
                  dilations=list(dilations), pads=pads, group=group)


def _layer(g: _Graph, layer: KerasLayer, xs: list[str]) -> str:
    c, w, name = layer.config, layer.weights, layer.name
    kind = layer.class_name
    x = xs[0] if xs else ""
    if kind in ("Conv2D", "DepthwiseConv2D", "SeparableConv2D"):
        s, d, pad = _pair(c.get("strides", 1)), _pair(c.get("dilation_rate", 1)), c.get("padding", "valid")
        bias = w.get("bias") if c.get("use_bias", True) else None
        act = c.get("activation", "linear")
        conv_out = name if act == "linear" else name + ".pre_act"
        if kind == "Conv2D":
            y = _conv(g, x, w["kernel"].transpose(3, 2, 0, 1), bias, conv_out, strides=s, dilations=d, padding=pad)
        elif kind == "DepthwiseConv2D":
            y = _conv(g, x, _dw_kernel(w["depthwise_kernel"]), bias, conv_out, strides=s, dilations=d, padding=pad,
                      group=g.shapes[x][0])
        else:
            dw = _conv(g, x, _dw_kernel(w["depthwise_kernel"]), None, name + ".depthwise", strides=s, dilations=d,
                       padding=pad, group=g.shapes[x][0])
            pw = w["pointwise_kernel"][0, 0].T[:, :, None, None]  # (1, 1, C*M, F) -> (F, C*M, 1, 1)
            y = _conv(g, dw, pw, bias, conv_out, strides=(1, 1), dilations=(1, 1), padding="valid")
        return y if act == "linear" else g.activation(y, act, name)
    if kind == "BatchNormalization":
        shape = g.shapes[x]
        axis = c.get("axis", -1)
        axis = axis[0] if isinstance(axis, list) and len(axis) == 1 else axis
        if axis not in (-1, len(shape)):  # channels_last: the channel axis is the last one (3 for NHWC)
            raise KerasPortError(f"layer {name!r}: BatchNormalization over axis {axis}; only the channel axis is read")
        ch = shape[0]
        gamma = w.get("gamma", np.ones(ch, np.float32)) if c.get("scale", True) else np.ones(ch, np.float32)
        beta = w.get("beta", np.zeros(ch, np.float32)) if c.get("center", True) else np.zeros(ch, np.float32)
        ins = [x, g.const(name + ".gamma", gamma), g.const(name + ".beta", beta),
               g.const(name + ".moving_mean", w["moving_mean"]), g.const(name + ".moving_variance",
                                                                        w["moving_variance"])]
        return g.node("BatchNormalization", ins, name, shape, epsilon=float(c.get("epsilon", 1e-3)))
    if kind == "Activation":
        return g.activation(x, c["activation"], name)
    if kind in ("MaxPooling2D", "AveragePooling2D"):
        k = _pair(c.get("pool_size", 2))
        s = _pair(c.get("strides") or k)
        pads, (oh, ow) = _spatial(g.shapes[x], k, s, (1, 1), c.get("padding", "valid"))
        shape = (g.shapes[x][0], oh, ow)
        if kind == "MaxPooling2D":
            return g.node("MaxPool", [x], name, shape, kernel_shape=list(k), strides=list(s), pads=pads)
        return g.node("AveragePool", [x], name, shape, kernel_shape=list(k), strides=list(s), pads=pads,
                      count_include_pad=0)
    if kind == "Add":
        shapes = {g.shapes[i] for i in xs}
        if len(shapes) != 1:
            raise KerasPortError(f"layer {name!r}: Add of tensors with shapes {sorted(shapes)}")
        return g.node("Sum", xs, name, g.shapes[xs[0]])
    if kind == "GlobalAveragePooling2D":
        ch = g.shapes[x][0]
        if c.get("keepdims", False):
            return g.node("GlobalAveragePool", [x], name, (ch, 1, 1))
        gap = g.node("GlobalAveragePool", [x], name + ".pool", (ch, 1, 1))
        return g.node("Flatten", [gap], name, (ch,), axis=1)
    if kind == "Dropout":
        return g.node("Identity", [x], name, g.shapes[x])
    raise KerasPortError(f"layer {name!r}: {kind} is not supported")  # _check caught it already


def to_onnx(model: KerasModel, *, doc: str = "", metadata: dict[str, str] | None = None):
    """The model as an ``onnx.ModelProto``: input ``input`` (N, C, H, W) float32, the output layer's tensor out."""
    import onnx
    from onnx import TensorProto, helper

    _check(model)
    g = _Graph()
    tensor: dict[str, str] = {}
    for layer in model.layers:
        if layer.class_name == "InputLayer":
            shape = layer.config.get("batch_input_shape") or layer.config.get("batch_shape")
            if not shape or len(shape) != 4 or any(v is None for v in shape[1:]):
                raise KerasPortError(f"input layer {layer.name!r}: batch_input_shape {shape}; the port needs a "
                                     f"fixed (None, H, W, C)")
            _, h, w, ch = (int(v) if v is not None else None for v in shape)
            g.shapes[INPUT_NAME] = (ch, h, w)
            tensor[layer.name] = INPUT_NAME
            continue
        tensor[layer.name] = _layer(g, layer, [tensor[i] for i in layer.inbound])
    out = tensor[model.outputs[0]]
    ch, h, w = g.shapes[INPUT_NAME]
    graph = helper.make_graph(
        g.nodes, model.name,
        [helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, ["N", ch, h, w])],
        [helper.make_tensor_value_info(out, TensorProto.FLOAT, ["N", *g.shapes[out]])],
        initializer=g.inits)
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                          producer_name="ferry benchmarks.peers.keras_h5", doc_string=doc)
    m.ir_version = IR_VERSION
    meta = {"source_format": f"keras {model.keras_version} HDF5 ({model.backend})", **(metadata or {})}
    for k, v in meta.items():
        m.metadata_props.add(key=k, value=v)
    onnx.checker.check_model(m, full_check=True)
    return m
