"""Read a TensorFlow frozen GraphDef (`frozen_inference_graph.pb`) without TensorFlow.

A frozen graph is one protobuf message (tensorflow/core/framework/graph.proto). Only the parts
needed to recover weights and the graph's shape facts are decoded, straight from the protobuf
wire format (https://protobuf.dev/programming-guides/encoding/):

    GraphDef    1: node (repeated NodeDef)
    NodeDef     1: name  2: op  3: input (repeated)  4: device  5: attr (map<string, AttrValue>)
    AttrValue   1: list  2: s  3: i  4: f  5: b  6: type  7: shape  8: tensor
    ListValue   2: s  3: i  4: f  5: b  6: type  7: shape  8: tensor
    TensorProto 1: dtype  2: tensor_shape  4: tensor_content  5: float_val  6: double_val
                7: int_val  8: string_val  10: int64_val  11: bool_val  13: half_val
    TensorShapeProto 2: dim (repeated Dim{1: size, 2: name})  3: unknown_rank

Malformed input raises GraphDefError (a ValueError) naming what was wrong and where.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np


class GraphDefError(ValueError):
    """The bytes are not a GraphDef this reader understands."""


# tensorflow/core/framework/types.proto DataType -> numpy dtype (only the ones a detection
# graph's constants use; others are reported by name).
DTYPES: dict[int, Any] = {
    1: np.float32, 2: np.float64, 3: np.int32, 4: np.uint8, 5: np.int16, 6: np.int8,
    7: object, 9: np.int64, 10: np.bool_, 17: np.uint16, 19: np.float16, 22: np.uint32,
    23: np.uint64,
}

_WIRE_VARINT, _WIRE_I64, _WIRE_LEN, _WIRE_I32 = 0, 1, 2, 5


def _read_varint(buf: memoryview, pos: int, end: int) -> tuple[int, int]:
    result = 0
    shift = 0
    while True:
        if pos >= end:
            raise GraphDefError(f"truncated varint at byte {pos}")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise GraphDefError(f"varint longer than 10 bytes at byte {pos}")


def _fields(buf: memoryview, start: int = 0, end: int | None = None
            ) -> Iterator[tuple[int, int, Any]]:
    """Yield (field_number, wire_type, value) of one message; LEN values are (start, end)."""
    end = len(buf) if end is None else end
    pos = start
    while pos < end:
        key, pos = _read_varint(buf, pos, end)
        num, wt = key >> 3, key & 7
        if num == 0:
            raise GraphDefError(f"field number 0 at byte {pos}")
        if wt == _WIRE_VARINT:
            val, pos = _read_varint(buf, pos, end)
        elif wt == _WIRE_I64:
            if pos + 8 > end:
                raise GraphDefError(f"truncated 64-bit field {num} at byte {pos}")
            val = (pos, pos + 8)
            pos += 8
        elif wt == _WIRE_LEN:
            n, pos = _read_varint(buf, pos, end)
            if pos + n > end:
                raise GraphDefError(
                    f"field {num} claims {n} bytes at byte {pos} but the message ends at {end} "
                    "(truncated or corrupt file)")
            val = (pos, pos + n)
            pos += n
        elif wt == _WIRE_I32:
            if pos + 4 > end:
                raise GraphDefError(f"truncated 32-bit field {num} at byte {pos}")
            val = (pos, pos + 4)
            pos += 4
        else:
            raise GraphDefError(f"unsupported wire type {wt} for field {num} at byte {pos}")
        yield num, wt, val


def _signed64(v: int) -> int:
    return v - (1 << 64) if v >= 1 << 63 else v


def _packed_varints(buf: memoryview, wt: int, val) -> list[int]:
    if wt == _WIRE_VARINT:
        return [_signed64(val)]
    out = []
    pos, end = val
    while pos < end:
        v, pos = _read_varint(buf, pos, end)
        out.append(_signed64(v))
    return out


def _packed_fixed(buf: memoryview, wt: int, val, fmt: str, size: int) -> list:
    pos, end = val
    if (end - pos) % size:
        raise GraphDefError(f"packed field length {end - pos} is not a multiple of {size}")
    return list(struct.unpack(f"<{(end - pos) // size}{fmt}", bytes(buf[pos:end])))


@dataclass
class Shape:
    dims: list[int] = field(default_factory=list)
    unknown_rank: bool = False


@dataclass
class NodeDef:
    name: str
    op: str
    inputs: list[str]
    attr: dict[str, Any]


def _parse_shape(buf: memoryview, start: int, end: int) -> Shape:
    shape = Shape()
    for num, wt, val in _fields(buf, start, end):
        if num == 2 and wt == _WIRE_LEN:
            size = 0
            for dn, dwt, dval in _fields(buf, *val):
                if dn == 1 and dwt == _WIRE_VARINT:
                    size = _signed64(dval)
            shape.dims.append(size)
        elif num == 3 and wt == _WIRE_VARINT:
            shape.unknown_rank = bool(val)
    return shape


def parse_tensor(buf: memoryview, start: int, end: int, where: str = "tensor") -> np.ndarray:
    """Decode a TensorProto into a numpy array (shape applied, scalar broadcast as TF does)."""
    dtype_enum = 0
    shape = Shape()
    content: bytes | None = None
    vals: list = []
    for num, wt, val in _fields(buf, start, end):
        if num == 1 and wt == _WIRE_VARINT:
            dtype_enum = val
        elif num == 2 and wt == _WIRE_LEN:
            shape = _parse_shape(buf, *val)
        elif num == 4 and wt == _WIRE_LEN:
            content = bytes(buf[val[0]:val[1]])
        elif num == 5:  # float_val
            vals += (_packed_fixed(buf, wt, val, "f", 4) if wt == _WIRE_LEN
                     else list(struct.unpack("<f", bytes(buf[val[0]:val[1]]))))
        elif num == 6:  # double_val
            vals += (_packed_fixed(buf, wt, val, "d", 8) if wt == _WIRE_LEN
                     else list(struct.unpack("<d", bytes(buf[val[0]:val[1]]))))
        elif num in (7, 10, 11, 13):  # int_val, int64_val, bool_val, half_val (as varints)
            vals += _packed_varints(buf, wt, val)
        elif num == 8 and wt == _WIRE_LEN:  # string_val
            vals.append(bytes(buf[val[0]:val[1]]))
    if dtype_enum not in DTYPES:
        raise GraphDefError(f"{where}: unsupported tensor dtype enum {dtype_enum}")
    dtype = DTYPES[dtype_enum]
    dims = [int(d) for d in shape.dims]
    count = int(np.prod(dims)) if dims else 1
    if content is not None and dtype is not object:
        arr = np.frombuffer(content, dtype=np.dtype(dtype).newbyteorder("<"))
        if arr.size != count:
            raise GraphDefError(f"{where}: tensor_content has {arr.size} values, shape {dims} "
                                f"needs {count}")
        return arr.astype(dtype).reshape(dims)
    if dtype_enum == 19:  # half_val holds raw fp16 bit patterns in int32s
        arr = np.array(vals, dtype=np.uint16).view(np.float16)
    else:
        arr = np.array(vals, dtype=dtype)
    if arr.size == count:
        return arr.reshape(dims)
    if arr.size == 0:
        return np.zeros(dims, dtype=dtype)
    if arr.size < count:  # TF repeats the last value to fill the shape
        arr = np.concatenate([arr, np.repeat(arr[-1:], count - arr.size)])
        return arr.reshape(dims)
    raise GraphDefError(f"{where}: {arr.size} values for shape {dims}")


def _parse_list(buf: memoryview, start: int, end: int, where: str) -> list:
    out: list = []
    for num, wt, val in _fields(buf, start, end):
        if num == 2 and wt == _WIRE_LEN:
            out.append(bytes(buf[val[0]:val[1]]))
        elif num == 3:
            out += _packed_varints(buf, wt, val)
        elif num == 4:
            out += (_packed_fixed(buf, wt, val, "f", 4) if wt == _WIRE_LEN
                    else list(struct.unpack("<f", bytes(buf[val[0]:val[1]]))))
        elif num == 5:
            out += [bool(v) for v in _packed_varints(buf, wt, val)]
        elif num == 6:
            out += _packed_varints(buf, wt, val)
        elif num == 7 and wt == _WIRE_LEN:
            out.append(_parse_shape(buf, *val))
        elif num == 8 and wt == _WIRE_LEN:
            out.append(parse_tensor(buf, *val, where=where))
    return out


def _parse_attr_value(buf: memoryview, start: int, end: int, where: str) -> Any:
    value: Any = None
    for num, wt, val in _fields(buf, start, end):
        if num == 1 and wt == _WIRE_LEN:
            value = _parse_list(buf, *val, where=where)
        elif num == 2 and wt == _WIRE_LEN:
            value = bytes(buf[val[0]:val[1]])
        elif num == 3 and wt == _WIRE_VARINT:
            value = _signed64(val)
        elif num == 4 and wt == _WIRE_I32:
            value = struct.unpack("<f", bytes(buf[val[0]:val[1]]))[0]
        elif num == 5 and wt == _WIRE_VARINT:
            value = bool(val)
        elif num == 6 and wt == _WIRE_VARINT:
            value = ("type", val)
        elif num == 7 and wt == _WIRE_LEN:
            value = _parse_shape(buf, *val)
        elif num == 8 and wt == _WIRE_LEN:
            value = parse_tensor(buf, *val, where=where)
        elif num == 9 and wt == _WIRE_LEN:
            value = ("placeholder", bytes(buf[val[0]:val[1]]).decode("utf-8", "replace"))
    return value


def _utf8(buf: memoryview, val, where: str) -> str:
    try:
        return bytes(buf[val[0]:val[1]]).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise GraphDefError(f"{where}: string is not UTF-8 ({exc})") from exc


def _parse_node(buf: memoryview, start: int, end: int, index: int) -> NodeDef:
    name, op, inputs, attr = "", "", [], {}
    raw_attrs = []
    for num, wt, val in _fields(buf, start, end):
        if wt != _WIRE_LEN:
            continue
        if num == 1:
            name = _utf8(buf, val, f"node #{index} name")
        elif num == 2:
            op = _utf8(buf, val, f"node #{index} op")
        elif num == 3:
            inputs.append(_utf8(buf, val, f"node #{index} input"))
        elif num == 5:
            raw_attrs.append(val)
    for a_start, a_end in raw_attrs:
        key, value = "", None
        for num, wt, val in _fields(buf, a_start, a_end):
            if num == 1 and wt == _WIRE_LEN:
                key = _utf8(buf, val, f"node {name!r} attr key")
            elif num == 2 and wt == _WIRE_LEN:
                value = _parse_attr_value(buf, *val, where=f"node {name!r} attr {key!r}")
        attr[key] = value
    if not name or not op:
        raise GraphDefError(f"node #{index} has no name or op (not a GraphDef?)")
    return NodeDef(name=name, op=op, inputs=inputs, attr=attr)


class GraphDef:
    """The nodes of a frozen graph, by name, in file order."""

    def __init__(self, nodes: list[NodeDef]):
        self.nodes: dict[str, NodeDef] = {}
        for n in nodes:
            if n.name in self.nodes:
                raise GraphDefError(f"duplicate node name {n.name!r}")
            self.nodes[n.name] = n

    @classmethod
    def from_bytes(cls, data: bytes) -> "GraphDef":
        if not data:
            raise GraphDefError("empty GraphDef")
        buf = memoryview(data)
        nodes = []
        for num, wt, val in _fields(buf):
            if num == 1 and wt == _WIRE_LEN:
                nodes.append(_parse_node(buf, *val, index=len(nodes)))
        if not nodes:
            raise GraphDefError("GraphDef has no nodes")
        return cls(nodes)

    @classmethod
    def from_file(cls, path: str | Path) -> "GraphDef":
        p = Path(path)
        if not p.is_file():
            raise GraphDefError(f"graph file not found: {p}")
        try:
            return cls.from_bytes(p.read_bytes())
        except GraphDefError as exc:
            raise GraphDefError(f"{p}: {exc}") from exc

    def constants(self) -> dict[str, np.ndarray]:
        """Every Const node's value, by node name."""
        return {name: n.attr["value"] for name, n in self.nodes.items()
                if n.op == "Const" and isinstance(n.attr.get("value"), np.ndarray)}

    def const(self, name: str) -> np.ndarray:
        n = self.nodes.get(name)
        if n is None or n.op != "Const":
            raise GraphDefError(f"no Const node named {name!r}")
        return n.attr["value"]

    def ops(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for n in self.nodes.values():
            counts[n.op] = counts.get(n.op, 0) + 1
        return counts
