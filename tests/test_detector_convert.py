"""GraphDef reader and converter: decoding, clear rejection of graphs that do not map, and the
full-conv SSD-MobileNetV2 / 91-class COCO layout (synthetic graph built with the real layer
names, since the zoo graphs are not on this machine)."""
import copy
import re
import struct

import numpy as np
import pytest
import torch

from services.detector.config import DetectorConfig
from services.detector.convert import GraphMappingError, convert_graph
from services.detector.graphdef import GraphDef, GraphDefError
from services.detector.model import SSD
from services.detector.weights import GRAPH_MEMBER, cache_path, fetch_pretrained


# --- a minimal protobuf writer for test graphs (Const nodes only) -------------------------
def _varint(n: int) -> bytes:
    out = bytearray()
    n &= (1 << 64) - 1
    while True:
        b = n & 0x7F
        n >>= 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _len_field(num: int, payload: bytes) -> bytes:
    return _varint(num << 3 | 2) + _varint(len(payload)) + payload


def _tensor(arr: np.ndarray, packed_floats: bool = False) -> bytes:
    dtype = {np.float32: 1, np.int32: 3}[arr.dtype.type]
    shape = b"".join(_len_field(2, _varint(1 << 3) + _varint(d)) for d in arr.shape)
    body = _varint(1 << 3) + _varint(dtype) + _len_field(2, shape)
    if packed_floats:
        body += _len_field(5, struct.pack(f"<{arr.size}f", *arr.ravel()))
    else:
        body += _len_field(4, arr.astype(arr.dtype.newbyteorder("<")).tobytes())
    return body


def _const_node(name: str, arr: np.ndarray, packed=False) -> bytes:
    attr_value = _len_field(8, _tensor(arr, packed))
    entry = _len_field(1, b"value") + _len_field(2, attr_value)
    return _len_field(1, _len_field(1, name.encode()) + _len_field(2, b"Const")
                      + _len_field(5, entry))


def encode_graph(consts: dict) -> bytes:
    return b"".join(_const_node(k, np.asarray(v)) for k, v in consts.items())


# --- fixtures --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def pb_path():
    cfg = DetectorConfig()
    fetch_pretrained(cfg.cache_dir, log=lambda m: None)
    return cache_path(cfg.cache_dir) / GRAPH_MEMBER


@pytest.fixture(scope="module")
def graph(pb_path):
    return GraphDef.from_file(pb_path)


def _copy(g: GraphDef) -> GraphDef:
    return copy.deepcopy(g)  # edits must not leak into other tests


def test_reader_decodes_hand_made_tensors():
    a = np.arange(24, dtype=np.float32).reshape(2, 3, 4) / 7
    b = np.array([[1.5, -2.0]], dtype=np.float32)
    c = np.array([3, -4, 5], dtype=np.int32)
    data = _const_node("a", a) + _const_node("b", b, packed=True) + _const_node("c", c)
    g = GraphDef.from_bytes(data)
    np.testing.assert_array_equal(g.const("a"), a)
    np.testing.assert_array_equal(g.const("b"), b)
    np.testing.assert_array_equal(g.const("c"), c)
    with pytest.raises(GraphDefError, match="no Const node named 'zz'"):
        g.const("zz")


def test_reader_reads_the_real_graph(graph):
    assert graph.nodes["image_tensor"].op == "Placeholder"
    w = graph.const("FeatureExtractor/MobilenetV2/Conv/weights")
    assert w.shape == (3, 3, 3, 32) and w.dtype == np.float32 and np.isfinite(w).all()
    node = graph.nodes["FeatureExtractor/MobilenetV2/expanded_conv_1/depthwise/depthwise"]
    assert node.attr["strides"] == [1, 2, 2, 1] and node.attr["padding"] == b"SAME"


def test_truncated_graph_is_rejected_with_a_clear_error(pb_path):
    data = pb_path.read_bytes()
    with pytest.raises(GraphDefError, match="truncated"):
        GraphDef.from_bytes(data[: len(data) // 2])
    with pytest.raises(GraphDefError, match="empty"):
        GraphDef.from_bytes(b"")


def test_missing_tensor_is_named(graph):
    g = _copy(graph)
    del g.nodes["BoxPredictor_3/ClassPredictor/weights"]
    with pytest.raises(GraphMappingError, match=re.escape("'BoxPredictor_3/ClassPredictor/weights'")):
        convert_graph(g, "edited.pb")


def test_unexpected_tensor_is_named(graph):
    g = _copy(graph)
    extra = GraphDef.from_bytes(_const_node("BoxPredictor_2/Extra/weights",
                                            np.zeros((1, 1, 4, 4), np.float32)))
    g.nodes.update(extra.nodes)
    with pytest.raises(GraphMappingError, match="unexpected.*BoxPredictor_2/Extra/weights"):
        convert_graph(g, "edited.pb")


def test_anchor_count_mismatch_is_named(graph):
    g = _copy(graph)
    node = g.nodes["MultipleGridAnchorGenerator/Sqrt_2/x"]
    node.attr["value"] = node.attr["value"][:5]
    div = g.nodes["MultipleGridAnchorGenerator/truediv_16/x"]
    div.attr["value"] = div.attr["value"][:5]
    with pytest.raises(GraphMappingError, match="BoxPredictor_2 predicts 6 boxes.*makes 5"):
        convert_graph(g, "edited.pb")


def test_wrong_shape_is_named(graph):
    g = _copy(graph)
    n = g.nodes["FeatureExtractor/MobilenetV2/expanded_conv_4/project/weights"]
    n.attr["value"] = np.zeros((1, 1, 192, 40), np.float32)  # 40 outputs, BatchNorm has 32
    with pytest.raises(GraphMappingError, match="expanded_conv_4/project/BatchNorm/moving_mean "
                                                r"has shape \(32,\), expected \(40,\)"):
        convert_graph(g, "edited.pb")
    g = _copy(graph)
    n = g.nodes["FeatureExtractor/MobilenetV2/expanded_conv_5/expand/weights"]
    n.attr["value"] = np.zeros((1, 1, 40, 192), np.float32)
    with pytest.raises(GraphMappingError, match="expanded_conv_5/expand/weights has 40 input "
                                                "channels, the layer before gives 32"):
        convert_graph(g, "edited.pb")


def test_full_conv_ssd_91_classes(graph):
    """ssd_mobilenet_v2_coco layout: same backbone, full 3x3 stride-2 extra convs, 1x1 box
    predictors with biases, 91 classes. Built from constants only (no graph nodes): the
    converter must fall back to the TF OD API defaults for strides, taps and anchors."""
    rng = np.random.default_rng(0)
    consts = {k: v for k, v in graph.constants().items()
              if k.startswith("FeatureExtractor/MobilenetV2/")
              and "layer_19" not in k and v.dtype == np.float32 and v.ndim >= 1}
    ch = 1280
    for k, (d1, d2) in zip(range(2, 6), [(256, 512), (128, 256), (128, 256), (64, 128)]):
        for name, shape in ((f"layer_19_1_Conv2d_{k}_1x1_{d1}", (1, 1, ch, d1)),
                            (f"layer_19_2_Conv2d_{k}_3x3_s2_{d2}", (3, 3, d1, d2))):
            s = "FeatureExtractor/MobilenetV2/" + name
            consts[s + "/weights"] = (rng.standard_normal(shape) * 0.05).astype(np.float32)
            n = shape[3]
            consts[s + "/BatchNorm/gamma"] = np.ones(n, np.float32)
            consts[s + "/BatchNorm/beta"] = np.zeros(n, np.float32)
            consts[s + "/BatchNorm/moving_mean"] = np.zeros(n, np.float32)
            consts[s + "/BatchNorm/moving_variance"] = np.ones(n, np.float32)
        ch = d2
    for i, (c_in, a) in enumerate([(576, 3), (1280, 6), (512, 6), (256, 6), (256, 6), (128, 6)]):
        for head, per in (("BoxEncodingPredictor", 4), ("ClassPredictor", 91)):
            consts[f"BoxPredictor_{i}/{head}/weights"] = (
                rng.standard_normal((1, 1, c_in, a * per)) * 0.01).astype(np.float32)
            consts[f"BoxPredictor_{i}/{head}/biases"] = np.zeros(a * per, np.float32)
    g = GraphDef.from_bytes(encode_graph(consts))
    spec, sd = convert_graph(g, "synthetic_ssd_coco.pb")
    assert spec.num_classes == 91 and spec.labels[1] == "person"
    assert [b.convs[0].kernel for b in spec.blocks if b.name.startswith("layer_19_2")] == [3] * 4
    assert spec.taps[0] == ("expanded_conv_13", "expansion")
    model = SSD(spec)
    model.load_state_dict(sd)
    with torch.inference_mode():
        rel, logits = model(torch.zeros(1, 3, 300, 300))
    assert rel.shape == (1, 1917, 4) and logits.shape == (1, 1917, 91)
    assert model.anchors((300, 300)).shape == (1917, 4)
