"""TF Object Detection API frozen graph (SSD / SSDLite MobileNetV2) -> torch SSD.

Everything the torch model needs is read from the graph: layer list and depths from the weight
shapes, strides from the conv nodes, which layers feed the box predictors from the predictors'
inputs, anchor scales and aspect ratios from MultipleGridAnchorGenerator's constants, box coder
scale factors, preprocessing, input size and NMS settings from their constants (each falling
back to the TF OD API default when a graph does not carry it). BatchNorm (FusedBatchNorm with
its own epsilon) is folded into the preceding conv.

A graph that does not fit raises GraphMappingError naming the missing, unexpected or
mis-shaped tensors.
"""
from __future__ import annotations

import io

import re
from pathlib import Path

import numpy as np
import torch

from services.detector.boxes import AnchorSpec, ssd_anchor_spec
from services.detector.graphdef import GraphDef
from services.detector.model import SSD, BlockSpec, ConvSpec, PredictorSpec, SSDSpec

FE = "FeatureExtractor/MobilenetV2/"
WEIGHT_LEAVES = ("weights", "depthwise_weights", "biases", "gamma", "beta",
                 "moving_mean", "moving_variance")
# MobileNetV2 strides by block (used when the graph lacks the conv node to read them from).
MOBILENET_V2_STRIDES = {"Conv": 2, "expanded_conv_1": 2, "expanded_conv_3": 2,
                        "expanded_conv_6": 2, "expanded_conv_13": 2}


class GraphMappingError(ValueError):
    """The graph's tensors do not map onto the SSD(Lite)-MobileNetV2 layout."""


class _Reader:
    def __init__(self, graph: GraphDef, name: str):
        self.g = graph
        self.name = name
        self.consts = graph.constants()
        self.used: set[str] = set()
        self.tensors: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def fail(self, msg: str) -> None:
        raise GraphMappingError(f"cannot map graph {self.name}: {msg}")

    def has(self, name: str) -> bool:
        return name in self.consts

    def take(self, name: str, shape_hint: str = "") -> np.ndarray:
        if name not in self.consts:
            self.fail(f"missing tensor {name!r}{shape_hint} (not an SSD(Lite)-MobileNetV2 graph "
                      "of the TF Object Detection API, or an edited/truncated one)")
        self.used.add(name)
        return np.asarray(self.consts[name], dtype=np.float32)

    def stride_of(self, scope: str, depthwise: bool, default: int) -> int:
        node = self.g.nodes.get(f"{scope}/depthwise" if depthwise else f"{scope}/Conv2D")
        if node is not None and isinstance(node.attr.get("strides"), list):
            s = node.attr["strides"]
            if len(s) == 4 and s[1] == s[2]:
                return int(s[1])
        return default

    def conv(self, scope: str, in_ch: int, depthwise: bool = False, stride: int = 1,
             relu6: bool = True) -> ConvSpec:
        """One conv layer; `stride` is the default when the graph has no conv node to read."""
        wname = f"{scope}/depthwise_weights" if depthwise else f"{scope}/weights"
        w = self.take(wname)
        if w.ndim != 4 or w.shape[0] != w.shape[1]:
            self.fail(f"{wname} has shape {w.shape}, expected [k, k, in, out]")
        k = int(w.shape[0])
        if w.shape[2] != in_ch:
            self.fail(f"{wname} has {w.shape[2]} input channels, the layer before gives {in_ch}")
        if depthwise:
            mult = int(w.shape[3])
            if mult != 1:
                self.fail(f"{wname}: depth multiplier {mult} is not supported (expected 1)")
            out_ch = in_ch
            wt = w.transpose(2, 3, 0, 1).reshape(in_ch * mult, 1, k, k)
        else:
            out_ch = int(w.shape[3])
            wt = w.transpose(3, 2, 0, 1)
        bn = f"{scope}/BatchNorm"
        if self.has(f"{bn}/moving_mean"):
            mean = self.take(f"{bn}/moving_mean"); var = self.take(f"{bn}/moving_variance")
            beta = self.take(f"{bn}/beta") if self.has(f"{bn}/beta") else np.zeros(out_ch, np.float32)
            gamma = self.take(f"{bn}/gamma") if self.has(f"{bn}/gamma") else np.ones(out_ch, np.float32)
            for nm, v in (("moving_mean", mean), ("moving_variance", var), ("beta", beta),
                          ("gamma", gamma)):
                if v.shape != (out_ch,):
                    self.fail(f"{bn}/{nm} has shape {v.shape}, expected ({out_ch},)")
            node = self.g.nodes.get(f"{bn}/FusedBatchNorm")
            eps = float(node.attr.get("epsilon", 1e-3)) if node is not None else 1e-3
            scale = gamma / np.sqrt(var.astype(np.float64) + eps).astype(np.float32)
            wt = wt * scale[:, None, None, None]
            bias = beta - mean * scale
            batchnorm = True
        elif self.has(f"{scope}/biases"):
            bias = self.take(f"{scope}/biases")
            if bias.shape != (out_ch,):
                self.fail(f"{scope}/biases has shape {bias.shape}, expected ({out_ch},)")
            batchnorm = False
        else:
            self.fail(f"missing tensor {bn + '/moving_mean'!r} or {scope + '/biases'!r}")
        stride = self.stride_of(scope, depthwise, stride)
        self.tensors[scope] = (np.ascontiguousarray(wt, dtype=np.float32),
                               np.ascontiguousarray(bias, dtype=np.float32))
        return ConvSpec(tf_scope=scope, in_ch=in_ch, out_ch=out_ch, kernel=k, stride=stride,
                        depthwise=depthwise, relu6=relu6, batchnorm=batchnorm)

    def scalar(self, name: str, default):
        v = self.consts.get(name)
        if v is None or np.size(v) != 1:
            return default
        self.used.add(name)
        return type(default)(np.asarray(v).reshape(()))


def _trace_input(g: GraphDef, name: str) -> str:
    """Follow Identity nodes back to the producing op."""
    seen = 0
    name = name.split(":")[0].lstrip("^")
    while name in g.nodes and g.nodes[name].op == "Identity" and seen < 100:
        name = g.nodes[name].inputs[0].split(":")[0].lstrip("^")
        seen += 1
    return name


def _backbone(r: _Reader) -> tuple[list[BlockSpec], int]:
    blocks = [BlockSpec("Conv", [r.conv(FE + "Conv", 3, stride=2)])]
    ch = blocks[0].convs[0].out_ch
    i = 0
    while True:
        name = "expanded_conv" if i == 0 else f"expanded_conv_{i}"
        scope = FE + name
        if not r.has(f"{scope}/project/weights"):
            break
        convs = []
        in_ch = ch
        if r.has(f"{scope}/expand/weights"):
            convs.append(r.conv(f"{scope}/expand", ch, stride=1))
            ch = convs[-1].out_ch
        convs.append(r.conv(f"{scope}/depthwise", ch, depthwise=True,
                            stride=MOBILENET_V2_STRIDES.get(name, 1)))
        stride = convs[-1].stride
        convs.append(r.conv(f"{scope}/project", ch, relu6=False, stride=1))
        ch = convs[-1].out_ch
        blocks.append(BlockSpec(name, convs, kind="inverted_residual",
                                residual=(stride == 1 and in_ch == ch),
                                expansion_index=0 if len(convs) == 3 else -1))
        i += 1
    if i == 0:
        r.fail(f"missing tensor {FE + 'expanded_conv/project/weights'!r}: no MobileNetV2 blocks")
    blocks.append(BlockSpec("Conv_1", [r.conv(FE + "Conv_1", ch, stride=1)]))
    return blocks, blocks[-1].convs[0].out_ch


def _extras(r: _Reader, ch: int) -> list[BlockSpec]:
    pat1 = re.compile(re.escape(FE) + r"(layer_19_1_Conv2d_(\d+)_1x1_\d+)/weights$")
    found = sorted(((int(m.group(2)), m.group(1)) for n in r.consts if (m := pat1.match(n))))
    blocks = []
    for k, name1 in found:
        blocks.append(BlockSpec(name1, [r.conv(FE + name1, ch, stride=1)]))
        ch = blocks[-1].convs[0].out_ch
        pat2 = re.compile(re.escape(FE) + rf"(layer_19_2_Conv2d_{k}_3x3_s2_\d+)/weights$")
        names2 = [m.group(1) for n in r.consts if (m := pat2.match(n))]
        if len(names2) != 1:
            r.fail(f"extra layer {k}: expected one tensor {FE}layer_19_2_Conv2d_{k}_3x3_s2_<depth>"
                   f"/weights, found {len(names2)}")
        name2 = names2[0]
        if r.has(f"{FE}{name2}_depthwise/depthwise_weights"):  # SSDLite: separable conv
            blocks.append(BlockSpec(name2 + "_depthwise",
                                    [r.conv(f"{FE}{name2}_depthwise", ch, depthwise=True, stride=2)]))
            blocks.append(BlockSpec(name2, [r.conv(FE + name2, ch, stride=1)]))
        else:  # SSD: full 3x3 stride-2 conv
            blocks.append(BlockSpec(name2, [r.conv(FE + name2, ch, stride=2)]))
        ch = blocks[-1].convs[0].out_ch
    if not blocks:
        r.fail(f"missing tensors {FE}layer_19_1_Conv2d_<k>_1x1_<depth>/weights: no extra "
               "feature layers")
    return blocks


def _tap_of(r: _Reader, i: int, blocks: list[BlockSpec]) -> tuple[str, str]:
    names = {b.name for b in blocks}
    for first in (f"BoxPredictor_{i}/BoxEncodingPredictor_depthwise/depthwise",
                  f"BoxPredictor_{i}/BoxEncodingPredictor/Conv2D"):
        node = r.g.nodes.get(first)
        if node is None or not node.inputs:
            continue
        src = node.inputs[0].split(":")[0]
        if not src.endswith("/expansion_output"):  # an Identity alias TF names the tap by
            src = _trace_input(r.g, src)
        if not src.startswith(FE):
            r.fail(f"BoxPredictor_{i} reads {src!r}, not a FeatureExtractor layer")
        rest = src[len(FE):]
        block, _, leaf = rest.partition("/")
        if block not in names:
            r.fail(f"BoxPredictor_{i} reads {src!r}: block {block!r} is not in the mapped layers")
        expansion = leaf == "expansion_output" or leaf.startswith("expand/")
        return (block, "expansion" if expansion else "output")
    # No graph nodes (constants only): TF OD API ssd_mobilenet_v2 layout.
    standard = [("expanded_conv_13", "expansion"), ("Conv_1", "output")]
    extra_outs = [b.name for b in blocks if b.name.startswith("layer_19_2_")
                  and not b.name.endswith("_depthwise")]
    standard += [(n, "output") for n in extra_outs]
    if i >= len(standard):
        r.fail(f"BoxPredictor_{i}: no feature map for it")
    return standard[i]


def _predictors(r: _Reader, blocks: list[BlockSpec]) -> tuple[list[PredictorSpec], list]:
    out_ch = {}
    for b in blocks:
        out_ch[(b.name, "output")] = b.convs[-1].out_ch
        if b.expansion_index >= 0:
            out_ch[(b.name, "expansion")] = b.convs[b.expansion_index].out_ch
    preds, taps = [], []
    i = 0
    while r.has(f"BoxPredictor_{i}/BoxEncodingPredictor/weights"):
        tap = _tap_of(r, i, blocks)
        ch = out_ch[tap]
        heads = {}
        for head in ("BoxEncodingPredictor", "ClassPredictor"):
            scope = f"BoxPredictor_{i}/{head}"
            convs = []
            if r.has(f"{scope}_depthwise/depthwise_weights"):
                convs.append(r.conv(f"{scope}_depthwise", ch, depthwise=True, stride=1))
            convs.append(r.conv(scope, ch, relu6=False, stride=1))
            heads[head] = convs
        box_out = heads["BoxEncodingPredictor"][-1].out_ch
        cls_out = heads["ClassPredictor"][-1].out_ch
        if box_out % 4:
            r.fail(f"BoxPredictor_{i}/BoxEncodingPredictor gives {box_out} channels, "
                   "not 4 per anchor")
        anchors = box_out // 4
        if cls_out % anchors:
            r.fail(f"BoxPredictor_{i}/ClassPredictor gives {cls_out} channels for {anchors} anchors")
        preds.append(PredictorSpec(heads["BoxEncodingPredictor"], heads["ClassPredictor"],
                                   anchors, cls_out // anchors))
        taps.append(tap)
        i += 1
    if not preds:
        r.fail("missing tensor 'BoxPredictor_0/BoxEncodingPredictor/weights': no box predictors")
    if len({p.num_classes for p in preds}) != 1:
        r.fail(f"box predictors disagree on the class count: {[p.num_classes for p in preds]}")
    return preds, taps


def _anchor_spec(r: _Reader, n_layers: int) -> AnchorSpec:
    """Per-layer (scale, aspect ratio) from the anchor generator's constants: aspect ratios are
    the x of MultipleGridAnchorGenerator/Sqrt[_i], scales the numerator of the RealDiv that
    divides by it (heights = scales / sqrt(ar))."""
    pre = "MultipleGridAnchorGenerator/"
    layers = []
    for i in range(n_layers):
        sqrt = pre + ("Sqrt" if i == 0 else f"Sqrt_{i}")
        if sqrt + "/x" not in r.consts:
            return ssd_anchor_spec(num_layers=n_layers)
        ars = np.asarray(r.consts[sqrt + "/x"], dtype=np.float32).ravel()
        div = [n for n in r.g.nodes.values() if n.op == "RealDiv" and n.name.startswith(pre)
               and len(n.inputs) == 2 and n.inputs[1] == sqrt]
        if len(div) != 1 or div[0].inputs[0] not in r.consts:
            return ssd_anchor_spec(num_layers=n_layers)
        scales = np.asarray(r.consts[div[0].inputs[0]], dtype=np.float32).ravel()
        if scales.shape != ars.shape:
            r.fail(f"anchor layer {i}: {scales.size} scales but {ars.size} aspect ratios")
        r.used.update({sqrt + "/x", div[0].inputs[0]})
        layers.append([(float(s), float(a)) for s, a in zip(scales, ars)])
    return AnchorSpec(layers)


def _nms_settings(r: _Reader) -> dict:
    out = {"nms_iou": 0.6, "nms_score_threshold": 1e-8, "max_per_class": 100, "max_total": 100}
    nms_nodes = [n for n in r.g.nodes.values() if n.op.startswith("NonMaxSuppression")]
    if nms_nodes:
        n = nms_nodes[0]
        ins = [i.split(":")[0] for i in n.inputs]
        if len(ins) > 3 and _trace_input(r.g, ins[3]) in r.consts:
            out["nms_iou"] = float(r.consts[_trace_input(r.g, ins[3])])
        if len(ins) > 4 and _trace_input(r.g, ins[4]) in r.consts:
            out["nms_score_threshold"] = float(r.consts[_trace_input(r.g, ins[4])])
        scope = n.name.rsplit("/non_max_suppression/", 1)[0].rsplit("/", 1)[0]
        mpc = [v for k, v in r.consts.items() if k.startswith(scope) and k.endswith(
            "MultiClassNonMaxSuppression/Minimum/x")]
        tot = [v for k, v in r.consts.items() if k.startswith(scope) and k.endswith(
            "MultiClassNonMaxSuppression/Minimum_1/x")]
        if mpc:
            out["max_per_class"] = int(np.asarray(mpc[0]).reshape(()))
        if tot:
            out["max_total"] = int(np.asarray(tot[0]).reshape(()))
    return out


def convert_graph(graph: GraphDef, name: str = "graph") -> tuple[SSDSpec, dict[str, torch.Tensor]]:
    """Map a frozen SSD(Lite)-MobileNetV2 graph to (spec, torch state dict)."""
    r = _Reader(graph, name)
    blocks, ch = _backbone(r)
    blocks += _extras(r, ch)
    preds, taps = _predictors(r, blocks)
    anchors = _anchor_spec(r, len(preds))
    for i, (p, n) in enumerate(zip(preds, anchors.per_location)):
        if p.num_anchors != n:
            r.fail(f"BoxPredictor_{i} predicts {p.num_anchors} boxes per location but the anchor "
                   f"generator makes {n}")
    unexpected = sorted(
        k for k in r.consts
        if (k.startswith("FeatureExtractor/") or k.startswith("BoxPredictor"))
        and k.rsplit("/", 1)[-1] in WEIGHT_LEAVES and k not in r.used)
    if unexpected:
        more = f" (+{len(unexpected) - 8} more)" if len(unexpected) > 8 else ""
        r.fail(f"unexpected weight tensors the SSD layout does not use: {unexpected[:8]}{more}")
    size = r.consts.get("Preprocessor/map/while/ResizeImage/stack")
    input_hw = (300, 300) if size is None or np.size(size) != 2 else tuple(int(v) for v in size)
    num_classes = preds[0].num_classes - 1
    labels = {1: "person"} if num_classes in (1, 90) else {}
    if not labels:
        r.fail(f"{num_classes} classes: expected 1 (person) or 90 (COCO, person = 1)")
    scale = tuple(r.scalar(f"Postprocessor/Decode/truediv{s}/y", d)
                  for s, d in (("", 10.0), ("_1", 10.0), ("_2", 5.0), ("_3", 5.0)))
    spec = SSDSpec(
        blocks=blocks, taps=taps, predictors=preds, anchors=anchors, input_hw=input_hw,
        preprocess_mul=r.scalar("Preprocessor/mul/x", 2.0 / 255.0),
        preprocess_sub=r.scalar("Preprocessor/sub/y", 1.0),
        box_scale=scale, labels=labels, source=name, **_nms_settings(r))
    model = SSD(spec)
    sd = {}
    for mod_name, mod in model.named_modules():
        scope = getattr(mod, "tf_scope", None)
        if scope is None:
            continue
        w, b = r.tensors[scope]
        sd[f"{mod_name}.weight"] = torch.from_numpy(w)
        sd[f"{mod_name}.bias"] = torch.from_numpy(b)
    missing, extra = model.load_state_dict(sd, strict=False)
    if missing or extra:
        r.fail(f"internal mapping mismatch: missing {missing}, unexpected {extra}")
    return spec, sd


def convert_pb(pb_path: str | Path) -> tuple[SSDSpec, dict[str, torch.Tensor]]:
    p = Path(pb_path)
    return convert_graph(GraphDef.from_file(p), name=p.name)


WEIGHTS_FORMAT = "sar-ssd-mobilenetv2-v1"


def save_weights(spec: SSDSpec, state_dict: dict, path: str | Path, **meta) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    # through a buffer: torch.save names the archive's folder after the file, so the same
    # weights saved under two names would differ in bytes
    buf = io.BytesIO()
    torch.save({"format": WEIGHTS_FORMAT, "spec": spec.to_dict(), "state_dict": state_dict,
                "meta": meta}, buf)
    tmp.write_bytes(buf.getvalue())
    tmp.replace(path)  # atomic: a crash never leaves a half-written cache file
    return path


def load_model(path: str | Path) -> SSD:
    """A detector from our .pt (spec + state dict) or straight from a TF frozen .pb."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"detector weights not found: {p}")
    if p.suffix == ".pb":
        spec, sd = convert_pb(p)
    else:
        try:
            blob = torch.load(p, map_location="cpu", weights_only=True)
        except Exception as exc:  # corrupt or foreign file
            raise ValueError(f"{p}: not a detector weights file ({exc})") from exc
        if not isinstance(blob, dict) or blob.get("format") != WEIGHTS_FORMAT:
            raise ValueError(f"{p}: not a {WEIGHTS_FORMAT} weights file")
        spec = SSDSpec.from_dict(blob["spec"])
        sd = blob["state_dict"]
    model = SSD(spec)
    try:
        model.load_state_dict(sd, strict=True)
    except RuntimeError as exc:
        raise ValueError(f"{p}: weights do not fit the model spec: {exc}") from exc
    if p.suffix != ".pb":
        scale = ((blob.get("meta") or {}).get("finetune") or {}).get("tile_person_px")
        model.tile_person_px = float(scale) if scale else None
    return model.eval()
