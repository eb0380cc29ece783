"""Fixtures of the perception tests: the fetched face model, real photos, the board bench."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from emobot.errors import EmobotError
from emobot.perception import facemodel


@pytest.fixture
def robustness_bench() -> ModuleType:
    """``bench/bench_board_robustness.py`` as a module (its scene draw, calibration recipe and
    ``run``), loaded afresh for each test; the tests draw with their own seeds."""
    path = Path(__file__).resolve().parents[2] / "bench" / "bench_board_robustness.py"
    spec = importlib.util.spec_from_file_location("bench_board_robustness", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def face_model_dir() -> Path:
    """The model cache after ``emobot models fetch`` (fetched here if CI did not do it yet)."""
    try:
        facemodel.ensure_model()
    except EmobotError as err:
        pytest.fail(f"the face model is not cached and fetching it failed: {err}")
    model_dir = facemodel.default_model_dir()
    if not (model_dir / facemodel.HDF5_FILENAME).is_file():
        # A cache written before the Keras source was kept beside the model.
        facemodel.fetch(model_dir)
    return model_dir


@pytest.fixture(scope="session")
def face_model_path(face_model_dir: Path) -> Path:
    return face_model_dir / facemodel.MODEL_FILENAME


@pytest.fixture(scope="session")
def keras_face_model(face_model_dir: Path) -> facemodel.KerasModel:
    return facemodel.read_keras_hdf5(face_model_dir / facemodel.HDF5_FILENAME)


@pytest.fixture(scope="session")
def astronaut_bgr() -> np.ndarray:
    """scikit-image's astronaut photo (Eileen Collins, NASA, public domain), as OpenCV BGR."""
    import cv2
    from skimage import data

    return cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR)


@pytest.fixture(scope="session")
def face_frame(astronaut_bgr: np.ndarray):
    """Factory: a 640×480 BGR frame with the astronaut's head at a given offset."""
    import cv2

    def make(dx: int = 0, dy: int = 0, size: int = 400, width: int = 640,
             height: int = 480) -> np.ndarray:
        frame = np.full((height, width, 3), 90, np.uint8)
        img = cv2.resize(astronaut_bgr, (size, size), interpolation=cv2.INTER_AREA)
        x0, y0 = (width - size) // 2 + dx, (height - size) // 2 + dy
        frame[y0:y0 + size, x0:x0 + size] = img
        return frame

    return make


def write_keras_hdf5(path: Path, layers: list[dict], weights: dict[str, dict[str, np.ndarray]],
                     *, input_layer: str, output_layer: str) -> Path:
    """Write a Keras-2-format model file (``model_config`` JSON + ``model_weights``) with h5py.

    ``layers`` are ``{"class_name", "name", "config", "inbound": [names]}``.
    """
    import json

    import h5py

    config = {
        "class_name": "Model",
        "config": {
            "name": "tiny",
            "layers": [
                {"class_name": lj["class_name"], "name": lj["name"],
                 "config": {"name": lj["name"], **lj["config"]},
                 "inbound_nodes": [[[n, 0, 0, {}] for n in lj["inbound"]]] if lj["inbound"] else []}
                for lj in layers
            ],
            "input_layers": [[input_layer, 0, 0]],
            "output_layers": [[output_layer, 0, 0]],
        },
    }
    with h5py.File(path, "w") as f:
        f.attrs["model_config"] = json.dumps(config).encode()
        f.attrs["keras_version"] = b"2.0.5"
        f.attrs["backend"] = b"tensorflow"
        mw = f.create_group("model_weights")
        mw.attrs["layer_names"] = np.array([lj["name"].encode() for lj in layers])
        for lj in layers:
            g = mw.create_group(lj["name"])
            names = [f"{lj['name']}_1/{k}:0" for k in weights.get(lj["name"], {})]
            g.attrs["weight_names"] = np.array([n.encode() for n in names])
            for key, arr in weights.get(lj["name"], {}).items():
                g.create_dataset(f"{lj['name']}_1/{key}:0", data=np.asarray(arr, np.float32))
    return path


@pytest.fixture(scope="session")
def write_keras():
    """:func:`write_keras_hdf5`, for tests that hand-make tiny Keras models."""
    return write_keras_hdf5
