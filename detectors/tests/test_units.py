"""yolo_udp.py's pieces in isolation: letterbox and its inverse, NMS, the output decoding,
class and --send parsing."""

import socket

import numpy as np
import pytest

import yolo_udp as Y
from conftest import COLUMNS, NAMES, raw_output


# --------------------------------------------------------------------------- letterbox


@pytest.mark.parametrize("w,h,in_w,in_h,ratio,left,top", [
    (320, 240, 64, 64, 0.2, 0, 8),        # landscape: bands top and bottom
    (240, 320, 64, 64, 0.2, 8, 0),        # portrait: bands left and right
    (1280, 720, 640, 640, 0.5, 0, 140),
    (640, 640, 640, 640, 1.0, 0, 0),      # nothing to do
    (100, 50, 640, 480, 6.4, 0, 80),      # upscaled
])
def test_letterbox_params(w, h, in_w, in_h, ratio, left, top):
    lb, new_w, new_h = Y.letterbox_params(w, h, in_w, in_h)
    assert lb.ratio == pytest.approx(ratio)
    assert (lb.left, lb.top) == (left, top)
    assert (new_w, new_h) == (round(w * ratio), round(h * ratio))
    assert left + new_w <= in_w and top + new_h <= in_h


def test_letterbox_image_puts_a_marker_where_the_mapping_says():
    """A white square in a 320x240 frame lands, in the 64x64 input, where the forward
    mapping puts it; the bands are the padding grey; the inverse mapping of its box in the
    input is its box in the frame."""
    frame = np.zeros((240, 320, 3), np.uint8)
    frame[100:150, 200:250] = 255  # x 200..250, y 100..150
    img, lb = Y.letterbox(frame, 64, 64)
    assert img.shape == (64, 64, 3)
    assert (img[:8] == Y.PAD_VALUE).all() and (img[56:] == Y.PAD_VALUE).all()
    # Forward: x' = x*0.2 + 0, y' = y*0.2 + 8 → x 40..50, y 28..38 (inside, away from the
    # edges the resize blurs).
    assert (img[29:37, 41:49] == 255).all()
    assert (img[8:27, :] == 0).all() and (img[39:56, :] == 0).all()
    back = Y.unletterbox(np.array([[40.0, 28.0, 50.0, 38.0]]), lb)
    np.testing.assert_allclose(back, [[200, 100, 250, 150]], atol=1e-9)


def test_unletterbox_clips_to_the_frame():
    lb, _, _ = Y.letterbox_params(320, 240, 64, 64)
    boxes = np.array([
        [-5.0, 2.0, 70.0, 20.0],   # past the left and right edges, into the top band
        [10.0, 58.0, 20.0, 63.0],  # wholly in the bottom band
        [30.0, 30.0, 40.0, 40.0],  # inside
    ])
    out = Y.unletterbox(boxes, lb)
    np.testing.assert_allclose(out, [[0, 0, 320, 60], [50, 240, 100, 240], [150, 110, 200, 160]],
                               atol=1e-9)


def test_unletterbox_portrait_with_side_bands():
    lb, _, _ = Y.letterbox_params(240, 320, 64, 64)  # ratio 0.2, left 8
    out = Y.unletterbox(np.array([[8.0, 0.0, 56.0, 64.0], [0.0, 10.0, 7.0, 20.0]]), lb)
    np.testing.assert_allclose(out, [[0, 0, 240, 320], [0, 50, 0, 100]], atol=1e-9)


# --------------------------------------------------------------------------- NMS


def test_iou():
    a = np.array([0.0, 0.0, 10.0, 10.0])
    others = np.array([[0, 0, 10, 10], [5, 0, 15, 10], [10, 10, 20, 20], [20, 20, 20, 30]], float)
    np.testing.assert_allclose(Y.iou_one_to_many(a, others), [1.0, 50 / 150, 0.0, 0.0])


def test_nms_suppresses_overlaps_above_the_threshold_only():
    boxes = np.array([
        [0, 0, 10, 10],     # 0: kept (best)
        [1, 1, 11, 11],     # 1: IoU 81/119 = 0.68 with 0: suppressed
        [5, 0, 15, 10],     # 2: IoU 1/3 with 0: kept at 0.45
        [100, 100, 110, 110],  # 3: alone: kept
        [6, 0, 16, 10],     # 4: IoU 0.67 with 2 (kept, higher score): suppressed
    ], float)
    scores = np.array([0.9, 0.8, 0.7, 0.3, 0.6])
    assert list(Y.nms(boxes, scores, 0.45)) == [0, 2, 3]
    # At 0.3 box 2 (IoU 1/3 with box 0) goes too; box 4 (IoU 0.25 with 0) then stays.
    assert list(Y.nms(boxes, scores, 0.3)) == [0, 4, 3]
    # At 0.7 box 1 (0.68 with box 0) stays; box 4 is still suppressed by box 2 (IoU 0.82).
    assert list(Y.nms(boxes, scores, 0.7)) == [0, 1, 2, 3]
    # At 0.85 nothing overlaps that much.
    assert list(Y.nms(boxes, scores, 0.85)) == [0, 1, 2, 4, 3]


def test_nms_identical_boxes_keep_one_and_empty_input():
    boxes = np.array([[0, 0, 10, 10]] * 3, float)
    assert list(Y.nms(boxes, np.array([0.5, 0.9, 0.7]), 0.45)) == [1]
    assert list(Y.nms(np.zeros((0, 4)), np.zeros(0), 0.45)) == []


def test_nms_is_per_class():
    boxes = np.array([[0, 0, 10, 10], [0, 0, 10, 10], [1, 1, 11, 11], [1, 0, 11, 10]], float)
    scores = np.array([0.9, 0.8, 0.7, 0.95])
    classes = np.array([0, 1, 0, 1])
    # Class 0: 0 suppresses 2; class 1: 3 suppresses 1. Result by score.
    assert list(Y.nms_per_class(boxes, scores, classes, 0.45)) == [3, 0]
    assert list(Y.nms_per_class(np.zeros((0, 4)), np.zeros(0), np.zeros(0, int), 0.45)) == []


# --------------------------------------------------------------------------- decoding


@pytest.mark.parametrize("transposed", [False, True])
def test_decode_both_layouts(transposed):
    out = raw_output(transposed)
    boxes, scores, classes = Y.decode(out, len(NAMES), 0.3, None)
    # Score ≥ 0.3: A, B, C, D, F, G (not E, not the empty anchor H), in column order.
    assert list(classes) == [0, 0, 2, 1, 2, 0]
    np.testing.assert_allclose(scores, [0.9, 0.8, 0.7, 0.95, 0.6, 0.9], rtol=1e-6)
    np.testing.assert_allclose(boxes[0], [10, 18, 30, 38])
    np.testing.assert_allclose(boxes[4], [50, 2, 70, 20])
    # The class filter.
    _, _, classes = Y.decode(out, len(NAMES), 0.3, {0, 2})
    assert list(classes) == [0, 0, 2, 2, 0]


def test_feature_axis_and_its_errors():
    assert Y.feature_axis((1, 84, 8400), 80) == 1
    assert Y.feature_axis((1, 8400, 84), 80) == 2
    with pytest.raises(Y.BridgeError, match="YOLOv5"):
        Y.feature_axis((1, 25200, 85), 80)
    with pytest.raises(Y.BridgeError, match="--names"):
        Y.feature_axis((1, 300, 6), 80)
    with pytest.raises(Y.BridgeError, match=r"\[1, 4 \+ classes, boxes\]"):
        Y.feature_axis((1, 84), 80)
    with pytest.raises(Y.BridgeError, match="unexpected model output shape"):
        Y.feature_axis((2, 84, 8400), 80)


# --------------------------------------------------------------------------- names, classes, --send


def test_parse_classes():
    assert Y.parse_classes(None, NAMES) is None
    assert Y.parse_classes("car,truck", NAMES) == {0, 2}
    assert Y.parse_classes("0, truck", NAMES) == {0, 2}
    with pytest.raises(Y.BridgeError, match="no class named 'bus'"):
        Y.parse_classes("car,bus", NAMES)
    with pytest.raises(Y.BridgeError, match="out of range"):
        Y.parse_classes("3", NAMES)
    assert Y.parse_classes("car,traffic light", Y.COCO_NAMES) == {2, 9}


def test_names_from_ultralytics_metadata():
    assert Y.names_from_metadata({"names": "{0: 'car', 1: 'person', 2: 'truck'}"}) == NAMES
    assert Y.names_from_metadata({"names": "['car', 'person']"}) == ["car", "person"]
    assert Y.names_from_metadata({}) is None
    assert Y.names_from_metadata({"names": "not python"}) is None
    assert Y.names_from_metadata({"names": "{1: 'a'}"}) is None  # not 0..n-1


def test_parse_send(monkeypatch):
    fam, addr = Y.parse_send("udp:127.0.0.1:14600")
    assert fam == socket.AF_INET and addr == ("127.0.0.1", 14600)
    assert Y.parse_send("udp:localhost:9")[1][1] == 9
    for bad, msg in [("127.0.0.1:14600", "expected udp:HOST:PORT"),
                     ("tcp:127.0.0.1:1", "expected udp:HOST:PORT"),
                     ("udp:127.0.0.1", "expected udp:HOST:PORT"),
                     ("udp:127.0.0.1:0", "not a number in 1..65535"),
                     ("udp:127.0.0.1:70000", "not a number in 1..65535"),
                     ("udp:127.0.0.1:port", "not a number in 1..65535")]:
        with pytest.raises(Y.BridgeError, match=msg):
            Y.parse_send(bad)

    # A name that does not resolve (the resolver is replaced: no query leaves the machine).
    def no_such_host(*_a, **_k):
        raise socket.gaierror(socket.EAI_NONAME, "Name or service not known")
    monkeypatch.setattr(Y.socket, "getaddrinfo", no_such_host)
    with pytest.raises(Y.BridgeError, match="cannot resolve 'no-such-host'"):
        Y.parse_send("udp:no-such-host:14600")


def test_datagram_is_the_documented_format():
    import json
    d = json.loads(Y.datagram(1765584000.12, 640, 480, [
        {"x0": 1.0, "y0": 2.0, "x1": 3.0, "y1": 4.0, "score": 0.5, "class": "car"}]))
    assert d == {"t": 1765584000.12, "w": 640, "h": 480, "detections": [
        {"x0": 1.0, "y0": 2.0, "x1": 3.0, "y1": 4.0, "score": 0.5, "class": "car"}]}


def test_draw_marks_the_box():
    frame = np.zeros((100, 100, 3), np.uint8)
    Y.draw(frame, [{"x0": 10, "y0": 20, "x1": 60, "y1": 80, "score": 0.9, "class": "car"}])
    assert frame[20, 30, 1] == 255 and frame[50, 10, 1] == 255  # top and left edges
    assert frame[50, 35].sum() == 0  # inside untouched



def test_nms_stops_at_max_keep_and_keeps_the_best():
    rng = np.random.default_rng(3)
    xy = rng.uniform(0, 1000, (500, 2))
    boxes = np.hstack([xy, xy + rng.uniform(5, 60, (500, 2))])
    scores = rng.uniform(0, 1, 500)
    classes = rng.integers(0, 5, 500)
    full = Y.nms_per_class(boxes, scores, classes, 0.45)
    assert list(Y.nms_per_class(boxes, scores, classes, 0.45, max_keep=20)) == list(full[:20])
    # The class shift is the per-class NMS done class by class.
    by_class = np.concatenate([np.flatnonzero(classes == c)[Y.nms(boxes[classes == c],
                                                                    scores[classes == c], 0.45)]
                               for c in range(5)])
    assert sorted(full) == sorted(by_class)
    assert all(np.diff(scores[full]) <= 0)
