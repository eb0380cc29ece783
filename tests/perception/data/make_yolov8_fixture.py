"""Recipe of ``yolov8n_w0625_nc4.onnx``: a real ultralytics YOLOv8 detection graph, reduced width.

The test fixture is what ultralytics' own ONNX exporter writes for its YOLOv8 model definition
(``yolov8n.yaml`` from the installed package, built by ``DetectionModel``), so the decoder in
:mod:`emobot.perception.yolo` is tested on the real output layout and ops (DFL softmax,
``dist2bbox``, anchor/stride concatenation, sigmoid class scores), not on a hand-made stub.
Only the width multiple is reduced (0.25 -> 0.0625; depth 0.33 as in ``n``) so that the file
stays under 2 MB; the graph's structure, input ``images [1, 3, 640, 640]`` and output
``output0 [1, 4 + nc, 8400]`` are those of YOLOv8n. The weights are ultralytics' own
initialisation under ``torch.manual_seed(0)``: untrained (no weights are downloaded). Classes
are the board reader's ``b B w W``.

Running it (the tests do not: they only read the committed file)::

    pip download ultralytics==8.4.190 torchvision==0.28.0 --no-deps -d /tmp/wheels
    pip install --no-deps --target /tmp/ultra /tmp/wheels/*.whl
    PYTHONPATH=/tmp/ultra YOLO_OFFLINE=1 python tests/perception/data/make_yolov8_fixture.py

``--no-deps`` because ultralytics' declared dependencies pull a torchvision for another torch.
torchvision 0.28.0 is the release made for torch 2.13, but PyPI's wheel is built against CUDA
torch, so its compiled ops do not load beside the CPU torch; ultralytics only needs
torchvision's Python side to import, and the Detect head exported here (no NMS in the graph)
never calls a torchvision op. torchvision registers fake kernels for ``torchvision::nms`` and
``torchvision::qnms`` at import even without its compiled library, which fails when the ops
are not declared; the recipe therefore declares their schemas (as torchvision's C++ library
would) before the import. Nothing else is patched.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
FIXTURE = HERE / "yolov8n_w0625_nc4.onnx"
WIDTH = 0.0625
CLASSES = {0: "b", 1: "B", 2: "w", 3: "W"}


def main() -> int:
    import torch

    lib = torch.library.Library("torchvision", "DEF")
    lib.define("nms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
    lib.define("qnms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")

    import ultralytics
    from ultralytics.engine.exporter import Exporter
    from ultralytics.nn.tasks import DetectionModel, yaml_model_load

    cfg = yaml_model_load("yolov8n.yaml")
    depth, _, max_channels = cfg["scales"]["n"]
    cfg["scales"]["n"] = [depth, WIDTH, max_channels]
    torch.manual_seed(0)
    model = DetectionModel(cfg, nc=len(CLASSES), verbose=False)
    model.task = "detect"
    model.names = dict(CLASSES)
    model.args = {"data": ""}
    with tempfile.TemporaryDirectory() as tmp:
        cwd = Path.cwd()
        try:
            os.chdir(tmp)
            out = Exporter(overrides={"format": "onnx", "imgsz": 640, "batch": 1,
                                      "simplify": False, "dynamic": False, "opset": 17,
                                      "device": "cpu"})(model=model)
        finally:
            os.chdir(cwd)
        shutil.copyfile(Path(tmp) / out, FIXTURE)
    print(f"ultralytics {ultralytics.__version__}, torch {torch.__version__}: wrote {FIXTURE} "
          f"({FIXTURE.stat().st_size / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
