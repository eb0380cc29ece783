"""The numpy reference: an independent NHWC forward pass of a Keras graph (float64), the
onnxruntime session used everywhere, and their comparison (:func:`compare_with_numpy`)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from emobot.perception.facemodel.common import INPUT_NAME, OUTPUT_NAME, ModelError
from emobot.perception.facemodel.keras import KerasModel, _pair


def _np_pad_amounts(n: int, k: int, s: int, d: int) -> tuple[int, int]:
    # Written independently of the ONNX builder on purpose: this is the reference.
    n_out = math.ceil(n / s)
    needed = (n_out - 1) * s + d * (k - 1) + 1
    extra = needed - n if needed > n else 0
    before = extra // 2
    return before, extra - before


def _np_pad(x: np.ndarray, kernel: tuple[int, int], strides: tuple[int, int],
            dilation: tuple[int, int], padding: str, fill: float) -> np.ndarray:
    if padding == "valid":
        return x
    ph = _np_pad_amounts(x.shape[1], kernel[0], strides[0], dilation[0])
    pw = _np_pad_amounts(x.shape[2], kernel[1], strides[1], dilation[1])
    return np.pad(x, ((0, 0), ph, pw, (0, 0)), constant_values=fill)


def _np_windows(x: np.ndarray, kernel: tuple[int, int], strides: tuple[int, int],
                dilation: tuple[int, int]) -> np.ndarray:
    """[N, H', W', C, kh, kw] views of the (already padded) NHWC input."""
    kh, kw = kernel
    eh, ew = (kh - 1) * dilation[0] + 1, (kw - 1) * dilation[1] + 1
    win = np.lib.stride_tricks.sliding_window_view(x, (eh, ew), axis=(1, 2))
    win = win[:, :: strides[0], :: strides[1], :, :: dilation[0], :: dilation[1]]
    return win


def _np_act(x: np.ndarray, activation: str | None) -> np.ndarray:
    if activation in (None, "linear"):
        return x
    if activation == "relu":
        return np.asarray(np.maximum(x, 0))
    if activation == "sigmoid":
        return np.asarray(1 / (1 + np.exp(-x)))
    if activation == "tanh":
        return np.asarray(np.tanh(x))
    if activation == "softmax":
        e = np.exp(x - x.max(axis=-1, keepdims=True))
        return np.asarray(e / e.sum(axis=-1, keepdims=True))
    raise ModelError(f"unsupported activation {activation!r}")


def numpy_forward(model: KerasModel, x: np.ndarray) -> np.ndarray:
    """Evaluate ``model`` on NHWC ``x`` with numpy alone, in float64 (the reference).

    Raises:
        ModelError: a layer type this reference does not implement.
    """
    values: dict[str, np.ndarray] = {}
    for layer in model.layers:
        cfg, wts = layer.config, layer.weights
        kind = layer.class_name
        if kind == "InputLayer":
            values[layer.name] = np.asarray(x, dtype=np.float64)
            continue
        ins = [values[n] for n in layer.inbound]
        v = ins[0]
        if kind in ("Conv2D", "SeparableConv2D", "DepthwiseConv2D"):
            kernel = _pair(cfg["kernel_size"])
            strides = _pair(cfg.get("strides", 1))
            dil = _pair(cfg.get("dilation_rate", 1))
            win = _np_windows(_np_pad(v, kernel, strides, dil, cfg.get("padding", "valid"), 0.0),
                              kernel, strides, dil)
            if kind == "Conv2D":
                y = np.einsum("nhwcij,ijcf->nhwf", win, wts["kernel"].astype(np.float64))
            else:
                dw = wts["depthwise_kernel"].astype(np.float64)  # [kh, kw, C, M]
                y = np.einsum("nhwcij,ijcm->nhwcm", win, dw).reshape(*win.shape[:3], -1)
                if kind == "SeparableConv2D":
                    pw = wts["pointwise_kernel"][0, 0].astype(np.float64)  # [C·M, F]
                    y = np.einsum("nhwc,cf->nhwf", y, pw)
            if cfg.get("use_bias", True):
                y = y + wts["bias"]
            v = _np_act(y, cfg.get("activation"))
        elif kind == "BatchNormalization":
            ch = v.shape[-1]
            gamma = wts.get("gamma", np.ones(ch))
            beta = wts.get("beta", np.zeros(ch))
            eps = float(cfg.get("epsilon", 1e-3))
            v = (v - wts["moving_mean"]) / np.sqrt(wts["moving_variance"].astype(np.float64) + eps)
            v = v * gamma + beta
        elif kind == "Activation":
            v = _np_act(v, cfg["activation"])
        elif kind == "ReLU":
            v = np.maximum(v, 0)
        elif kind == "MaxPooling2D":
            pool = _pair(cfg["pool_size"])
            strides = _pair(cfg.get("strides") or pool)
            padded = _np_pad(v, pool, strides, (1, 1), cfg.get("padding", "valid"), -np.inf)
            v = _np_windows(padded, pool, strides, (1, 1)).max(axis=(-2, -1))
        elif kind == "Add":
            v = np.sum(ins, axis=0)
        elif kind == "GlobalAveragePooling2D":
            v = v.mean(axis=(1, 2))
        elif kind == "Flatten":
            v = v.reshape(v.shape[0], -1)
        elif kind == "Dense":
            v = v @ wts["kernel"].astype(np.float64)
            if cfg.get("use_bias", True):
                v = v + wts["bias"]
            v = _np_act(v, cfg.get("activation"))
        elif kind in ("Dropout", "SpatialDropout2D", "GaussianNoise"):
            pass
        else:
            raise ModelError(f"layer {layer.name!r}: unsupported Keras layer type {kind!r}")
        values[layer.name] = v
    return values[model.output_name]


def onnx_session(path_or_bytes: Path | bytes, *, threads: int = 1) -> Any:
    """An onnxruntime CPU session with ``threads`` intra-op threads (1: stay on one core).

    Raises:
        ModelError: the file is missing or onnxruntime cannot load it.
    """
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.log_severity_level = 3
    if isinstance(path_or_bytes, Path):
        if not path_or_bytes.is_file():
            raise ModelError(f"{path_or_bytes}: no such model file")
        source: str | bytes = str(path_or_bytes)
    else:
        source = path_or_bytes
    try:
        return ort.InferenceSession(source, sess_options=opts, providers=["CPUExecutionProvider"])
    except Exception as err:  # onnxruntime raises its own untyped exceptions
        where = path_or_bytes if isinstance(path_or_bytes, Path) else "model"
        raise ModelError(f"{where}: onnxruntime cannot load it ({err})") from None


def compare_with_numpy(model: KerasModel, onnx_bytes: bytes, *, n: int = 4,
                       seed: int = 0) -> float:
    """Max |ONNX − numpy| over ``n`` random inputs uniform in [−1, 1]."""
    rng = np.random.default_rng(seed)
    h, w, c = model.input_shape
    x = rng.uniform(-1, 1, size=(n, h, w, c)).astype(np.float32)
    sess = onnx_session(onnx_bytes)
    got = sess.run([OUTPUT_NAME], {INPUT_NAME: x.transpose(0, 3, 1, 2)})[0]
    want = numpy_forward(model, x)
    return float(np.max(np.abs(got.astype(np.float64) - want)))
