"""Reading a Keras model (layer graph and weights) from an hdf5 file with h5py alone.

The layer graph comes from the file's ``model_config`` attribute (Keras JSON), the weights from
its ``model_weights`` group; layers are returned in topological order (:class:`KerasModel`).
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from emobot.perception.facemodel.common import ModelError


@dataclass(frozen=True)
class KerasLayer:
    """One layer of a Keras functional graph: its class, config, inputs and weights by name."""

    name: str
    class_name: str
    config: dict[str, Any]
    inbound: tuple[str, ...]
    weights: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass(frozen=True)
class KerasModel:
    """A Keras model read from hdf5: layers in topological order, one input, one output."""

    layers: tuple[KerasLayer, ...]
    input_name: str
    output_name: str
    #: (H, W, C) of the input, channels last as Keras stores it
    input_shape: tuple[int, int, int]
    keras_version: str = ""

    def layer(self, name: str) -> KerasLayer:
        for layer in self.layers:
            if layer.name == name:
                return layer
        raise KeyError(name)


def _history_names(obj: Any) -> Iterator[str]:
    """Layer names referenced by a Keras 3 ``inbound_nodes`` entry (``keras_history``)."""
    if isinstance(obj, dict):
        hist = obj.get("config", {}).get("keras_history") if "config" in obj else None
        if isinstance(hist, list) and hist:
            yield str(hist[0])
            return
        for value in obj.values():
            yield from _history_names(value)
    elif isinstance(obj, list):
        for value in obj:
            yield from _history_names(value)


def _inbound(layer_json: dict[str, Any]) -> tuple[str, ...]:
    nodes = layer_json.get("inbound_nodes") or []
    if not nodes:
        return ()
    if len(nodes) > 1:
        raise ModelError(f"layer {layer_json.get('name')!r} is shared (called {len(nodes)} times)")
    node = nodes[0]
    if isinstance(node, dict):  # Keras 3: {"args": [...tensors...], "kwargs": {...}}
        return tuple(_history_names(node.get("args", [])))
    # Keras 2: [[name, node_index, tensor_index, kwargs], ...]
    return tuple(str(entry[0]) for entry in node)


def _weight_key(name: str) -> str:
    """``'conv2d_1_1/kernel:0'`` -> ``'kernel'``."""
    return name.rsplit("/", 1)[-1].split(":", 1)[0]


def _read_weights(group: Any, layer_name: str) -> dict[str, np.ndarray]:
    if layer_name not in group:
        return {}
    sub = group[layer_name]
    names = [n.decode() if isinstance(n, bytes) else str(n)
             for n in sub.attrs.get("weight_names", [])]
    out: dict[str, np.ndarray] = {}
    for name in names:
        out[_weight_key(name)] = np.asarray(sub[name], dtype=np.float32)
    return out


def read_keras_hdf5(path: Path) -> KerasModel:
    """Read a Keras (2.x or 3 legacy ``.h5``) functional or sequential model saved to hdf5.

    Raises:
        ModelError: the file is missing, not hdf5, weights-only, or not a supported graph.
    """
    import h5py

    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: no such file")
    try:
        handle = h5py.File(path, "r")
    except OSError as err:
        raise ModelError(f"{path}: not a readable HDF5 file ({err})") from None
    with handle as f:
        raw = f.attrs.get("model_config")
        if raw is None:
            raise ModelError(
                f"{path}: no 'model_config' attribute: a weights-only file cannot be converted "
                "(save the whole model with model.save(..., save_format='h5'))"
            )
        try:
            config = json.loads(raw.decode() if isinstance(raw, bytes) else str(raw))
        except json.JSONDecodeError as err:
            raise ModelError(f"{path}: model_config is not valid JSON ({err})") from None
        weights_group = f.get("model_weights", f)
        raw_version = f.attrs.get("keras_version", b"")
        keras_version = (raw_version.decode() if isinstance(raw_version, bytes)
                         else str(raw_version))
        try:
            return _parse_config(config, weights_group, keras_version, path)
        except (KeyError, TypeError, ValueError, IndexError) as err:
            raise ModelError(
                f"{path}: malformed Keras model ({type(err).__name__}: {err})") from None


def _parse_config(config: dict[str, Any], weights_group: Any, keras_version: str,
                  path: Path) -> KerasModel:
    class_name = config.get("class_name")
    body = config.get("config", {})
    layers_json: list[dict[str, Any]] = body["layers"] if isinstance(body, dict) else body
    layers: list[KerasLayer] = []
    input_shape: Sequence[Any] | None = None
    if class_name == "Sequential":
        previous: str | None = None
        for lj in layers_json:
            cfg = lj["config"]
            shape = cfg.get("batch_input_shape") or cfg.get("batch_shape")
            if previous is None and lj["class_name"] != "InputLayer":
                if shape is None:
                    raise ModelError(f"{path}: sequential model without an input shape")
                layers.append(KerasLayer("input", "InputLayer", {"batch_input_shape": shape}, ()))
                previous = "input"
            name = cfg["name"]
            inbound = () if lj["class_name"] == "InputLayer" else (previous,) if previous else ()
            layers.append(KerasLayer(name, lj["class_name"], cfg, tuple(inbound),
                                     _read_weights(weights_group, name)))
            previous = name
        input_name, output_name = layers[0].name, layers[-1].name
    elif class_name in ("Model", "Functional"):
        for lj in layers_json:
            name = lj.get("name") or lj["config"]["name"]
            layers.append(KerasLayer(name, lj["class_name"], lj["config"], _inbound(lj),
                                     _read_weights(weights_group, name)))
        ins, outs = body["input_layers"], body["output_layers"]
        # Keras 2 nests [[name, 0, 0]]; Keras 3 may store a single [name, 0, 0].
        ins = ins if isinstance(ins[0], list) else [ins]
        outs = outs if isinstance(outs[0], list) else [outs]
        if len(ins) != 1 or len(outs) != 1:
            raise ModelError(f"{path}: only single-input, single-output models are supported")
        input_name, output_name = str(ins[0][0]), str(outs[0][0])
    else:
        raise ModelError(f"{path}: unsupported Keras model class {class_name!r}")
    first = next(layer for layer in layers if layer.name == input_name)
    input_shape = first.config.get("batch_input_shape") or first.config.get("batch_shape")
    if not input_shape or len(input_shape) != 4 or any(d is None for d in input_shape[1:]):
        raise ModelError(f"{path}: input shape {input_shape} is not a fixed [N, H, W, C] image")
    for layer in layers:
        fmt = layer.config.get("data_format", "channels_last")
        if fmt not in (None, "channels_last"):
            raise ModelError(f"{path}: layer {layer.name!r} uses data_format={fmt!r}")
    h, w, c = (int(d) for d in input_shape[1:])
    return KerasModel(tuple(_toposort(layers, path)), input_name, output_name, (h, w, c),
                      keras_version)


def _toposort(layers: list[KerasLayer], path: Path) -> list[KerasLayer]:
    by_name = {layer.name: layer for layer in layers}
    done: set[str] = set()
    order: list[KerasLayer] = []
    # The stored order is already topological in practice; re-check instead of trusting it.
    pending = list(layers)
    while pending:
        progressed = False
        for layer in list(pending):
            missing = [n for n in layer.inbound if n not in by_name]
            if missing:
                raise ModelError(f"{path}: layer {layer.name!r} reads unknown layer {missing[0]!r}")
            if all(n in done for n in layer.inbound):
                order.append(layer)
                done.add(layer.name)
                pending.remove(layer)
                progressed = True
        if not progressed:
            raise ModelError(f"{path}: the layer graph has a cycle")
    return order


def _pair(value: Any) -> tuple[int, int]:
    if isinstance(value, int):
        return value, value
    a, b = value
    return int(a), int(b)
