"""Building an ONNX graph from a :class:`~emobot.perception.facemodel.keras.KerasModel` with
``onnx.helper`` (no TensorFlow, no torch): input NCHW ``[N, C, H, W]``, output ``[N, classes]``.

Keras semantics kept (see :mod:`emobot.perception.facemodel`): 'same' padding with the extra
pixel after, max-pool padding that never wins, separable convolutions as depthwise + pointwise.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from emobot.perception.facemodel.common import INPUT_NAME, OPSET, OUTPUT_NAME, ModelError
from emobot.perception.facemodel.keras import KerasLayer, KerasModel, _pair


def _onnx_same_pads(size: int, kernel: int, stride: int, dilation: int = 1) -> tuple[int, int]:
    """TF/Keras 'same' padding along one axis: (before, after), the extra pixel after."""
    out = -(-size // stride)
    total = max((out - 1) * stride + (kernel - 1) * dilation + 1 - size, 0)
    return total // 2, total - total // 2


class _GraphBuilder:
    """Accumulates ONNX nodes and initializers while tracking (C, H, W) per tensor."""

    def __init__(self) -> None:
        self.nodes: list[Any] = []
        self.initializers: list[Any] = []
        self.shapes: dict[str, tuple[int, ...]] = {}

    def const(self, name: str, array: np.ndarray) -> str:
        from onnx import numpy_helper

        self.initializers.append(numpy_helper.from_array(np.ascontiguousarray(array), name))
        return name

    def node(self, op: str, inputs: list[str], output: str, shape: tuple[int, ...],
             **attrs: Any) -> str:
        from onnx import helper

        self.nodes.append(helper.make_node(op, inputs, [output], name=output, **attrs))
        self.shapes[output] = shape
        return output


def _conv_attrs(size_hw: tuple[int, int], kernel: tuple[int, int], strides: tuple[int, int],
                dilation: tuple[int, int], padding: str) -> tuple[dict[str, Any], tuple[int, int]]:
    if padding == "same":
        ph = _onnx_same_pads(size_hw[0], kernel[0], strides[0], dilation[0])
        pw = _onnx_same_pads(size_hw[1], kernel[1], strides[1], dilation[1])
        pads = [ph[0], pw[0], ph[1], pw[1]]
    elif padding == "valid":
        pads = [0, 0, 0, 0]
    else:
        raise ModelError(f"unsupported padding {padding!r}")
    out_h = (size_hw[0] + pads[0] + pads[2] - (kernel[0] - 1) * dilation[0] - 1) // strides[0] + 1
    out_w = (size_hw[1] + pads[1] + pads[3] - (kernel[1] - 1) * dilation[1] - 1) // strides[1] + 1
    attrs = {"kernel_shape": list(kernel), "strides": list(strides), "pads": pads,
             "dilations": list(dilation)}
    return attrs, (out_h, out_w)


def _hw(shape: tuple[int, ...], name: str) -> tuple[int, int]:
    if len(shape) != 3:
        raise ModelError(f"layer {name!r}: needs an image (H, W, C) input, got shape {shape}")
    return shape[1], shape[2]


_ONNX_ACTIVATIONS = {"relu": "Relu", "sigmoid": "Sigmoid", "tanh": "Tanh", "softmax": "Softmax"}


def _activation(b: _GraphBuilder, x: str, name: str, activation: str | None) -> str:
    if activation in (None, "linear"):
        return x
    op = _ONNX_ACTIVATIONS.get(str(activation))
    if op is None:
        raise ModelError(f"layer {name!r}: unsupported activation {activation!r}")
    shape = b.shapes[x]
    # Keras softmax is over the last (channel) axis; in NCHW that is axis 1.
    attrs = {"axis": 1} if op == "Softmax" else {}
    return b.node(op, [x], f"{name}/{op.lower()}", shape, **attrs)


def _conv(b: _GraphBuilder, layer: KerasLayer, xs: list[str]) -> str:
    """Conv2D, SeparableConv2D (depthwise then pointwise, bias after) and DepthwiseConv2D."""
    cfg, name, wts, kind = layer.config, layer.name, layer.weights, layer.class_name
    x = xs[0]
    kernel = _pair(cfg["kernel_size"])
    attrs, (oh, ow) = _conv_attrs(_hw(b.shapes[x], name), kernel, _pair(cfg.get("strides", 1)),
                                  _pair(cfg.get("dilation_rate", 1)), cfg.get("padding", "valid"))
    if kind == "Conv2D":
        if int(cfg.get("groups", 1)) != 1:
            raise ModelError(f"layer {name!r}: grouped Conv2D is not supported")
        kern = wts["kernel"].transpose(3, 2, 0, 1)  # HWIO -> OIHW
        inputs = [x, b.const(f"{name}/W", kern)]
        if cfg.get("use_bias", True):
            inputs.append(b.const(f"{name}/B", wts["bias"]))
        y = b.node("Conv", inputs, f"{name}/conv", (kern.shape[0], oh, ow), **attrs)
    else:
        dw = wts["depthwise_kernel"]  # [kh, kw, C, M]
        cin, mult = dw.shape[2], dw.shape[3]
        # output channel c*M + m, which is ONNX's group-contiguous order
        dw_onnx = dw.transpose(2, 3, 0, 1).reshape(cin * mult, 1, *dw.shape[:2])
        inputs = [x, b.const(f"{name}/DW", dw_onnx)]
        if kind == "DepthwiseConv2D" and cfg.get("use_bias", True):
            inputs.append(b.const(f"{name}/B", wts["bias"]))
        y = b.node("Conv", inputs, f"{name}/depthwise", (cin * mult, oh, ow),
                   group=int(cin), **attrs)
        if kind == "SeparableConv2D":
            pw = wts["pointwise_kernel"].transpose(3, 2, 0, 1)
            inputs = [y, b.const(f"{name}/PW", pw)]
            if cfg.get("use_bias", True):
                inputs.append(b.const(f"{name}/B", wts["bias"]))
            y = b.node("Conv", inputs, f"{name}/pointwise", (pw.shape[0], oh, ow),
                       kernel_shape=[1, 1])
    return _activation(b, y, name, cfg.get("activation"))


def _batch_norm(b: _GraphBuilder, layer: KerasLayer, xs: list[str]) -> str:
    cfg, name, wts = layer.config, layer.name, layer.weights
    x = xs[0]
    shape = b.shapes[x]
    axis = cfg.get("axis", -1)
    axis = axis[0] if isinstance(axis, list) else axis
    if axis not in (-1, 3) or len(shape) != 3:
        raise ModelError(f"layer {name!r}: BatchNormalization only over channels")
    n_ch = shape[0]
    gamma = wts.get("gamma", np.ones(n_ch, np.float32))
    beta = wts.get("beta", np.zeros(n_ch, np.float32))
    inputs = [x, b.const(f"{name}/scale", gamma), b.const(f"{name}/bias", beta),
              b.const(f"{name}/mean", wts["moving_mean"]),
              b.const(f"{name}/var", wts["moving_variance"])]
    return b.node("BatchNormalization", inputs, f"{name}/bn", shape,
                  epsilon=float(cfg.get("epsilon", 1e-3)))


def _activation_layer(b: _GraphBuilder, layer: KerasLayer, xs: list[str]) -> str:
    return _activation(b, xs[0], layer.name, layer.config["activation"])


def _relu(b: _GraphBuilder, layer: KerasLayer, xs: list[str]) -> str:
    cfg = layer.config
    if cfg.get("max_value") or cfg.get("negative_slope"):
        raise ModelError(f"layer {layer.name!r}: unsupported Keras layer type 'ReLU' "
                         "with max_value/negative_slope")
    return b.node("Relu", [xs[0]], f"{layer.name}/relu", b.shapes[xs[0]])


def _max_pool(b: _GraphBuilder, layer: KerasLayer, xs: list[str]) -> str:
    cfg, name, x = layer.config, layer.name, xs[0]
    shape = b.shapes[x]
    pool = _pair(cfg["pool_size"])
    strides = _pair(cfg.get("strides") or pool)
    attrs, (oh, ow) = _conv_attrs(_hw(shape, name), pool, strides, (1, 1),
                                  cfg.get("padding", "valid"))
    del attrs["dilations"]
    # ONNX MaxPool ignores padded cells (they never win), which is Keras' -inf padding.
    return b.node("MaxPool", [x], f"{name}/maxpool", (shape[0], oh, ow), **attrs)


def _add(b: _GraphBuilder, layer: KerasLayer, xs: list[str]) -> str:
    shape = b.shapes[xs[0]]
    if len(xs) > 2:
        return b.node("Sum", xs, f"{layer.name}/sum", shape)
    return b.node("Add", xs, f"{layer.name}/add", shape)


def _global_avg_pool(b: _GraphBuilder, layer: KerasLayer, xs: list[str]) -> str:
    shape = b.shapes[xs[0]]
    g = b.node("GlobalAveragePool", [xs[0]], f"{layer.name}/gap", (shape[0], 1, 1))
    return b.node("Flatten", [g], f"{layer.name}/flatten", (shape[0],), axis=1)


def _flatten(b: _GraphBuilder, layer: KerasLayer, xs: list[str]) -> str:
    shape = b.shapes[xs[0]]
    # Keras flattens H, W, C (channels last): transpose NCHW back before flattening.
    t = b.node("Transpose", [xs[0]], f"{layer.name}/nhwc", (shape[1], shape[2], shape[0]),
               perm=[0, 2, 3, 1])
    return b.node("Flatten", [t], f"{layer.name}/flatten", (math.prod(shape),), axis=1)


def _dense(b: _GraphBuilder, layer: KerasLayer, xs: list[str]) -> str:
    cfg, name, wts, x = layer.config, layer.name, layer.weights, xs[0]
    if len(b.shapes[x]) != 1:
        raise ModelError(f"layer {name!r}: Dense on a non-flat tensor")
    kern = wts["kernel"]  # [in, out]
    inputs = [x, b.const(f"{name}/W", kern)]
    if cfg.get("use_bias", True):
        inputs.append(b.const(f"{name}/B", wts["bias"]))
    y = b.node("Gemm", inputs, f"{name}/gemm", (kern.shape[1],))
    return _activation(b, y, name, cfg.get("activation"))


def _identity(b: _GraphBuilder, layer: KerasLayer, xs: list[str]) -> str:
    return xs[0]  # dropout and noise layers are the identity at inference


_Emitter = Callable[[_GraphBuilder, KerasLayer, list[str]], str]
#: Keras layer type -> the step that adds its ONNX nodes and returns its output tensor
EMITTERS: dict[str, _Emitter] = {
    "Conv2D": _conv,
    "SeparableConv2D": _conv,
    "DepthwiseConv2D": _conv,
    "BatchNormalization": _batch_norm,
    "Activation": _activation_layer,
    "ReLU": _relu,
    "MaxPooling2D": _max_pool,
    "Add": _add,
    "GlobalAveragePooling2D": _global_avg_pool,
    "Flatten": _flatten,
    "Dense": _dense,
    "Dropout": _identity,
    "SpatialDropout2D": _identity,
    "GaussianNoise": _identity,
}


def _emit_layers(b: _GraphBuilder, model: KerasModel) -> str:
    """Every layer in topological order; returns the tensor of the model's output layer."""
    h, w, c = model.input_shape
    out: dict[str, str] = {}
    for layer in model.layers:
        if layer.class_name == "InputLayer":
            b.shapes[INPUT_NAME] = (c, h, w)
            out[layer.name] = INPUT_NAME
            continue
        emit = EMITTERS.get(layer.class_name)
        if emit is None:
            raise ModelError(
                f"layer {layer.name!r}: unsupported Keras layer type {layer.class_name!r}")
        out[layer.name] = emit(b, layer, [out[n] for n in layer.inbound])
    return out[model.output_name]


def _finish(b: _GraphBuilder, model: KerasModel, final: str, *, opset: int, doc: str) -> Any:
    """Name the output, wrap the nodes into a checked ``ModelProto``."""
    from onnx import TensorProto, checker, helper

    h, w, c = model.input_shape
    b.nodes.append(helper.make_node("Identity", [final], [OUTPUT_NAME], name=OUTPUT_NAME))
    graph = helper.make_graph(
        b.nodes, "mini_xception",
        [helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, ["N", c, h, w])],
        [helper.make_tensor_value_info(OUTPUT_NAME, TensorProto.FLOAT, ["N", *b.shapes[final]])],
        initializer=b.initializers,
    )
    onnx_model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)],
                                   producer_name="emobot.perception.facemodel", doc_string=doc)
    # Loadable by older onnxruntime builds too.
    onnx_model.ir_version = 8
    checker.check_model(onnx_model)
    return onnx_model


def to_onnx(model: KerasModel, *, opset: int = OPSET, doc: str = "") -> Any:
    """Build an ONNX ``ModelProto`` computing ``model`` (input NCHW ``[N, C, H, W]``): each
    layer through its step in :data:`EMITTERS`, then the output and the checked model.

    Raises:
        ModelError: a layer type, activation or option the converter does not handle.
    """
    b = _GraphBuilder()
    final = _emit_layers(b, model)
    return _finish(b, model, final, opset=opset, doc=doc)
