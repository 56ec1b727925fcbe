"""Fixtures for detectors/yolo_udp.py: a tiny ONNX model built here with onnx.helper, whose
output is a fixed YOLOv8-layout tensor (gated by the image's brightness, so that dark
frames give no box), and a short synthetic video written with OpenCV."""

import sys
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

DETECTORS = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(DETECTORS))

SCRIPT = DETECTORS / "yolo_udp.py"

NAMES = ["car", "person", "truck"]
IN_W = IN_H = 64          # the tiny model's input
VIDEO_W, VIDEO_H = 320, 240  # letterboxed into 64x64: ratio 0.2, 8 px of padding top and bottom

# The frames of the synthetic video: bright ones make the model emit its boxes, dark ones
# make it emit nothing (all scores zero).
FRAME_BRIGHT = [True, True, False, True, False, True]


def _box(x0, y0, x1, y1, cls, score, other=0.05):
    """One column of the raw output: cx, cy, w, h (input pixels), then the class scores."""
    scores = [other] * len(NAMES)
    scores[cls] = score
    return [(x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0, *scores]


# The model's boxes in its 64x64 input, and what must come out of each (names: car 0,
# person 1, truck 2). The test runs use --classes car,truck (or 0,2) and --score 0.3.
COLUMNS = [
    # A: a car, kept. In the frame: ((10-0)/0.2, (18-8)/0.2, ...) = (50, 50, 150, 150).
    _box(10, 18, 30, 38, 0, 0.90),
    # B: a car overlapping A (IoU 0.68 > 0.45) with a lower score: suppressed by NMS.
    _box(12, 20, 32, 40, 0, 0.80),
    # C: a truck at B's place: kept, NMS is per class. (60, 60, 160, 160).
    _box(12, 20, 32, 40, 2, 0.70),
    # D: a person, the highest score: removed by --classes.
    _box(40, 30, 60, 50, 1, 0.95),
    # E: a car below --score 0.3: removed.
    _box(40, 12, 50, 22, 0, 0.10, other=0.0),
    # F: a truck reaching into the padding and past the right edge: clipped to the frame,
    # (250, 0, 320, 60).
    _box(50, 2, 70, 20, 2, 0.60),
    # G: a car wholly in the top padding: nothing of it is in the frame, dropped.
    _box(20, 0, 30, 6, 0, 0.90),
    # H: an empty anchor, as most of a real model's 8400 are.
    _box(0, 0, 0, 0, 0, 0.0, other=0.0),
]

EXPECTED = [  # highest score first
    {"x0": 50.0, "y0": 50.0, "x1": 150.0, "y1": 150.0, "score": 0.9, "class": "car"},
    {"x0": 60.0, "y0": 60.0, "x1": 160.0, "y1": 160.0, "score": 0.7, "class": "truck"},
    {"x0": 250.0, "y0": 0.0, "x1": 320.0, "y1": 60.0, "score": 0.6, "class": "truck"},
]


def raw_output(transposed=False):
    """The model's output for a bright frame: [1, 4 + nc, N], or [1, N, 4 + nc]."""
    out = np.array(COLUMNS, dtype=np.float32).T[None]  # (1, 7, 8)
    return np.ascontiguousarray(out.transpose(0, 2, 1)) if transposed else out


def build_model(path, output, names_metadata=None, in_shape=(1, 3, IN_H, IN_W), fp16=False):
    """An ONNX model: output = constant * (mean(image) > 0.4). The mean of a letterboxed
    black 320x240 frame is 0.11 (its grey padding), of a bright one about 0.7. With fp16 the
    input is FP16, as in an export with half=True."""
    const = numpy_helper.from_array(np.asarray(output, dtype=np.float32), "boxes")
    nodes = [helper.make_node("Cast", ["images"], ["pixels"], to=TensorProto.FLOAT)] if fp16 else []
    nodes += [
        helper.make_node("Constant", [], ["boxes"], value=const),
        helper.make_node("ReduceMean", ["pixels" if fp16 else "images"], ["mean"], keepdims=0),
        helper.make_node("Constant", [], ["threshold"],
                         value=numpy_helper.from_array(np.array(0.4, np.float32))),
        helper.make_node("Greater", ["mean", "threshold"], ["bright"]),
        helper.make_node("Cast", ["bright"], ["gate"], to=TensorProto.FLOAT),
        helper.make_node("Mul", ["boxes", "gate"], ["output0"]),
    ]
    graph = helper.make_graph(
        nodes, "tiny_yolo",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT16 if fp16 else TensorProto.FLOAT,
                                       list(in_shape))],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, list(np.shape(output)))])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)],
                              producer_name="boxtrack-tests")
    model.ir_version = 8  # read by any recent ONNX Runtime
    if names_metadata is not None:
        helper.set_model_props(model, {"names": names_metadata})
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def write_video(path, bright=FRAME_BRIGHT, fps=10):
    """A short MJPG AVI: bright frames (grey 200 with a darker square), dark frames (black)."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (VIDEO_W, VIDEO_H))
    assert writer.isOpened(), "OpenCV cannot write an MJPG AVI here"
    for b in bright:
        frame = np.zeros((VIDEO_H, VIDEO_W, 3), np.uint8)
        if b:
            frame[:] = 200
            frame[50:150, 50:150] = (40, 80, 160)
        writer.write(frame)
    writer.release()
    return path


@pytest.fixture
def video(tmp_path):
    return write_video(tmp_path / "clip.avi")


@pytest.fixture
def names_file(tmp_path):
    p = tmp_path / "names.txt"
    p.write_text("# the tiny model's classes\n" + "\n".join(NAMES) + "\n")
    return p
