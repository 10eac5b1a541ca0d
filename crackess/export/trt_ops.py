"""Which ONNX ops and attributes an exported crackess graph may use, for TensorRT 8.6 and 10.x.

The allow-list is written from the ONNX-TensorRT operator support matrices
(``docs/operators.md`` of onnx-tensorrt for TensorRT 8.5, the oldest release
with GridSample, and 10.x): an op is allowed when both list it as supported,
and it is not one that needs data-dependent shapes or control flow. The
restrictions the matrices state for ops we use are checked too:

* Resize: modes ``nearest`` / ``linear`` only (no ``cubic``, no antialias),
  and one of the listed coordinate transformations;
* TopK's ``K``, Slice's, Squeeze's, Unsqueeze's and ReduceX's ``axes`` and
  CumSum's ``axis``: constants (initializers or Constant nodes);
* Range: integer inputs (float Range needs constant inputs);
* ScatterND / ScatterElements: not at all (TensorRT 8.6 ignores their
  ``reduction`` attribute, which would silently change results);
* LayerNormalization: not in 8.5's matrix, so graphs are exported at opset
  16, where LayerNorm is plain arithmetic;
* NonZero (the dynamic-tile graphs' one data-dependent op): added in
  TensorRT 8.5 together with GridSample (onnx-tensorrt changelog, 8.5 GA),
  and supported in 10.x, so it raises no version floor; the batch of tiles
  after it has a data-dependent size, which TensorRT 8.5+ builds without an
  optimisation profile. Static graphs (``--static-tiles``) have no NonZero.
* Loop (the dynamic graphs' connected-component rounds, which stop when a
  round changes nothing, at most 64, and run only the maps still changing,
  picked by a NonZero inside the body): listed in both matrices, but **not
  built here** (nor a data-dependent batch inside a TensorRT loop), and
  ONNX-TensorRT's Loop import is reported to differ from
  ONNX Runtime (onnx/onnx-tensorrt#891, open: one iteration more). A round
  more on converged labels changes nothing, so such an engine gives the same
  labels (only a map still unconverged at the cap of 64 would differ). A
  second Loop compares the erosion's kernel rows up to the batch's largest
  kernel, one fixed one-row Pad per round; a round past the last row
  re-reads the outermost one, which changes nothing.
  ``--unrolled-cc`` or ``--static-tiles`` export both unrolled,
  without a Loop. A Loop's body is checked like the main graph and may not
  hold another Loop.
* Pad: constant mode. Shifts in CMRM pad one side and crop the other (a
  negative pad, ONNX Pad-11 semantics); ONNX-TensorRT lowers Pad to a
  fill-mode slice with start ``-pad_before``, which crops where pads are
  negative.

None of this replaces building an engine: no TensorRT was available to this
project (``docs/export.md``).
"""

from __future__ import annotations

import os

import onnx

from .onnx_walk import subgraphs

# Supported (Y) in both the 8.5 and the 10.x matrices, minus control flow other than Loop and the
# data-dependent ops other than NonZero.
TRT_ALLOWED_OPS = frozenset("""
Abs Acos Acosh Add And ArgMax ArgMin Asin Asinh Atan Atanh AveragePool BatchNormalization Cast Ceil Celu Clip
Concat Constant ConstantOfShape Conv ConvTranspose Cos Cosh CumSum DepthToSpace Div Dropout Einsum Elu Equal Erf
Exp Expand EyeLike Flatten Floor Gather GatherElements GatherND Gemm GlobalAveragePool GlobalMaxPool Greater
GreaterOrEqual GridSample HardSigmoid HardSwish Identity InstanceNormalization LeakyRelu Less LessOrEqual Log
LogSoftmax LRN LpNormalization MatMul Max MaxPool Mean Min Mod Mul Neg Not Or Pad Pow PRelu Range Reciprocal
ReduceL1 ReduceL2 ReduceLogSum ReduceLogSumExp ReduceMax ReduceMean ReduceMin ReduceProd ReduceSum
ReduceSumSquare Relu Reshape Resize Round Selu Shape Sigmoid Sign Sin Sinh Size Slice Softmax Softplus Softsign
SpaceToDepth Split Sqrt Squeeze Sub Sum Tan Tanh ThresholdedRelu Tile TopK Transpose Unsqueeze Where Xor
NonZero Loop
""".split())

# Never in an exported crackess graph, whatever a matrix says.
TRT_FORBIDDEN_OPS = frozenset({"OneHot", "Unique", "Compress", "If", "Scan", "NonMaxSuppression",
                               "ScatterND", "ScatterElements", "Scatter", "SequenceConstruct", "SequenceAt",
                               "LayerNormalization", "RandomUniform", "RandomNormal", "RandomUniformLike",
                               "RandomNormalLike"})

RESIZE_MODES = frozenset({"nearest", "linear"})
RESIZE_TRANSFORMS = frozenset({"half_pixel", "pytorch_half_pixel", "tf_half_pixel_for_nn", "asymmetric",
                               "align_corners"})
# (op, input index) pairs that must be constants
_CONST_INPUTS = {"TopK": (1,), "Slice": (3,), "Squeeze": (1,), "Unsqueeze": (1,), "CumSum": (1,),
                 "ReduceSum": (1,)}


def check_trt_compatible(path: str | os.PathLike) -> list[str]:
    """Problems that would stop TensorRT 8.6 / 10.x from building ``path`` (empty list: none found)."""
    model = onnx.load(os.fspath(path), load_external_data=False)
    g = model.graph
    int_types = {onnx.TensorProto.INT32, onnx.TensorProto.INT64}
    value_types = {}
    inferred = onnx.shape_inference.infer_shapes(model)

    def note_types(graph) -> None:
        # loop bodies too: their names are unique across the model (crackess exports)
        for vi in list(graph.value_info) + list(graph.input) + list(graph.output):
            value_types[vi.name] = vi.type.tensor_type.elem_type
        for init in graph.initializer:
            value_types[init.name] = init.data_type
        for node in graph.node:
            for sub in subgraphs(node):
                note_types(sub)

    note_types(inferred.graph)
    problems: list[str] = []

    def nodes(graph, outer: set[str], depth: int):
        """Every node with the constants it can see; a Loop's body inherits the outer scope's."""
        scope = outer | {i.name for i in graph.initializer}
        scope |= {o for n in graph.node if n.op_type == "Constant" for o in n.output}
        for node in graph.node:
            yield node, scope, depth
            for sub in subgraphs(node):
                yield from nodes(sub, scope, depth + 1)

    for node, consts, depth in nodes(g, set(), 0):
        op = node.op_type
        where = f"{op} node {node.name or node.output[0]!r}" + (" (in a subgraph)" if depth else "")
        if op in TRT_FORBIDDEN_OPS or op not in TRT_ALLOWED_OPS:
            problems.append(f"{where}: op not allowed for TensorRT")
            continue
        if op == "Loop" and depth:
            problems.append(f"{where}: nested Loop")
            continue
        attrs = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
        if op == "Resize":
            mode = attrs.get("mode", b"nearest")
            mode = mode.decode() if isinstance(mode, bytes) else mode
            ctm = attrs.get("coordinate_transformation_mode", b"half_pixel")
            ctm = ctm.decode() if isinstance(ctm, bytes) else ctm
            if mode not in RESIZE_MODES:
                problems.append(f"{where}: Resize mode {mode!r} (TensorRT has nearest and linear)")
            if ctm not in RESIZE_TRANSFORMS:
                problems.append(f"{where}: Resize coordinate transformation {ctm!r}")
            if attrs.get("antialias", 0):
                problems.append(f"{where}: antialiased Resize")
        for idx in _CONST_INPUTS.get(op, ()):
            if len(node.input) > idx and node.input[idx] and node.input[idx] not in consts:
                problems.append(f"{where}: input {idx} must be a constant")
        if op == "Range" and any(value_types.get(i) not in int_types for i in node.input if i not in consts):
            problems.append(f"{where}: Range with non-integer, non-constant inputs")
    return problems


__all__ = ["TRT_ALLOWED_OPS", "TRT_FORBIDDEN_OPS", "check_trt_compatible"]
