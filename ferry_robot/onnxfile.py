"""What an ONNX file refers to outside itself, read from its protobuf wire format (no ``onnx`` package on the robot).

A bundle's sha256 covers ``model.onnx`` only. ONNX lets a tensor keep its bytes in an *external data* file beside the
model (``TensorProto.data_location = EXTERNAL`` with ``external_data`` entries), and onnxruntime then reads that
file from the model's folder, or from the working directory when the model is given as bytes. Such bytes are covered
by no checksum, so a bundle's model must carry every tensor itself: :func:`external_tensors` finds the ones that do
not, in the graph's initializers, sparse initializers, tensor attributes and every subgraph.
"""

from __future__ import annotations

from typing import Iterator, List, Tuple

# field numbers (onnx.proto3)
_MODEL_GRAPH = 7
_GRAPH_NODE, _GRAPH_INITIALIZER, _GRAPH_SPARSE = 1, 5, 15
_NODE_ATTRIBUTE = 5
_ATTR_T, _ATTR_G, _ATTR_TENSORS, _ATTR_GRAPHS, _ATTR_SPARSE, _ATTR_SPARSES = 5, 6, 10, 11, 22, 23
_SPARSE_VALUES, _SPARSE_INDICES = 1, 2
_TENSOR_NAME, _TENSOR_EXTERNAL_DATA, _TENSOR_DATA_LOCATION = 8, 13, 14
_EXTERNAL = 1


class NotONNX(ValueError):
    """The bytes are not a well-formed protobuf message where an ONNX model's would be."""


def _varint(buf: memoryview, i: int, end: int) -> Tuple[int, int]:
    shift, out = 0, 0
    while True:
        if i >= end or shift > 63:
            raise NotONNX("truncated or overlong varint at byte {}".format(i))
        b = buf[i]
        i += 1
        out |= (b & 0x7F) << shift
        if not b & 0x80:
            return out, i
        shift += 7


def _fields(buf: memoryview, start: int, end: int) -> Iterator[Tuple[int, int, int, int]]:
    """(field number, wire type, value or start, end) of each field of the message in buf[start:end]."""
    i = start
    while i < end:
        key, i = _varint(buf, i, end)
        field, wt = key >> 3, key & 7
        if wt == 0:
            v, i = _varint(buf, i, end)
            yield field, wt, v, i
        elif wt == 1:
            i += 8
            yield field, wt, 0, i
        elif wt == 5:
            i += 4
            yield field, wt, 0, i
        elif wt == 2:
            n, i = _varint(buf, i, end)
            if i + n > end:
                raise NotONNX("field {} runs past its message (byte {})".format(field, i))
            yield field, wt, i, i + n
            i += n
        else:
            raise NotONNX("wire type {} at byte {}".format(wt, i))
        if i > end:
            raise NotONNX("field {} runs past its message".format(field))


def _tensor(buf: memoryview, s: int, e: int, out: List[str]) -> None:
    name, external = "", False
    for f, wt, a, b in _fields(buf, s, e):
        if f == _TENSOR_NAME and wt == 2:
            name = bytes(buf[a:b]).decode("utf-8", "replace")
        elif f == _TENSOR_EXTERNAL_DATA and wt == 2:
            external = True
        elif f == _TENSOR_DATA_LOCATION and wt == 0 and a == _EXTERNAL:
            external = True
    if external:
        out.append(name or "<unnamed>")


def _sparse(buf: memoryview, s: int, e: int, out: List[str]) -> None:
    for f, wt, a, b in _fields(buf, s, e):
        if f in (_SPARSE_VALUES, _SPARSE_INDICES) and wt == 2:
            _tensor(buf, a, b, out)


def _graph(buf: memoryview, s: int, e: int, out: List[str], depth: int) -> None:
    if depth > 64:
        raise NotONNX("subgraphs nested deeper than 64")
    for f, wt, a, b in _fields(buf, s, e):
        if wt != 2:
            continue
        if f == _GRAPH_INITIALIZER:
            _tensor(buf, a, b, out)
        elif f == _GRAPH_SPARSE:
            _sparse(buf, a, b, out)
        elif f == _GRAPH_NODE:
            for nf, nwt, na, nb in _fields(buf, a, b):
                if nf != _NODE_ATTRIBUTE or nwt != 2:
                    continue
                for af, awt, aa, ab in _fields(buf, na, nb):
                    if awt != 2:
                        continue
                    if af in (_ATTR_T, _ATTR_TENSORS):
                        _tensor(buf, aa, ab, out)
                    elif af in (_ATTR_SPARSE, _ATTR_SPARSES):
                        _sparse(buf, aa, ab, out)
                    elif af in (_ATTR_G, _ATTR_GRAPHS):
                        _graph(buf, aa, ab, out, depth + 1)


def external_tensors(blob: bytes) -> List[str]:
    """Names of the tensors in the ONNX model ``blob`` whose data lives outside it (empty: self-contained)."""
    buf = memoryview(blob)
    out: List[str] = []
    graphs = [(a, b) for f, wt, a, b in _fields(buf, 0, len(buf)) if f == _MODEL_GRAPH and wt == 2]
    if not graphs:
        raise NotONNX("no graph")
    for a, b in graphs:
        _graph(buf, a, b, out, 0)
    return out
