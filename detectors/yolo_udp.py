#!/usr/bin/env python3
"""A YOLO detector that sends its boxes to boxtrack over UDP.

Reads frames with OpenCV (a camera index, a video file, an RTSP URL or a GStreamer
pipeline), runs a YOLOv8/v11 model exported to ONNX with ONNX Runtime, and sends one
datagram per processed frame in the format of docs/detection.md:

    {"t": <capture time, time.time() right after the grab>, "w": W, "h": H,
     "detections": [{"x0", "y0", "x1", "y1", "score", "class"}, ...]}

Frames with no box are sent too (``"detections": []``), in capture order. The model's
output is ``[1, 4 + nc, N]`` (cx, cy, w, h in the model's input pixels, then one score per
class, no objectness) or its transpose ``[1, N, 4 + nc]``. Boxes are mapped back from the
letterboxed input to the full image, clipped, filtered by score and class, and reduced by
a class-aware NMS.

    python detectors/yolo_udp.py --model yolov8n.onnx --source 0 --classes car,truck

Exit status: 0 at the end of a video file or on SIGINT/SIGTERM, 1 when a live capture
stops delivering frames, 2 for a bad argument, model, capture or --send address.
"""

from __future__ import annotations

import argparse
import ast
import json
import math
import os
import re
import signal
import socket
import sys
import time
from dataclasses import dataclass

import numpy as np

# COCO's 80 class names in the order the YOLO models are trained with: the names used when
# neither --names nor the model's metadata give them.
COCO_NAMES = [
    "person", "bicycle", "car", "motorcycle", "airplane", "bus", "train", "truck", "boat",
    "traffic light", "fire hydrant", "stop sign", "parking meter", "bench", "bird", "cat",
    "dog", "horse", "sheep", "cow", "elephant", "bear", "zebra", "giraffe", "backpack",
    "umbrella", "handbag", "tie", "suitcase", "frisbee", "skis", "snowboard", "sports ball",
    "kite", "baseball bat", "baseball glove", "skateboard", "surfboard", "tennis racket",
    "bottle", "wine glass", "cup", "fork", "knife", "spoon", "bowl", "banana", "apple",
    "sandwich", "orange", "broccoli", "carrot", "hot dog", "pizza", "donut", "cake", "chair",
    "couch", "potted plant", "bed", "dining table", "toilet", "tv", "laptop", "mouse",
    "remote", "keyboard", "cell phone", "microwave", "oven", "toaster", "sink",
    "refrigerator", "book", "clock", "vase", "scissors", "teddy bear", "hair drier",
    "toothbrush",
]
assert len(COCO_NAMES) == 80

PAD_VALUE = 114  # the grey the YOLO models are trained with in the letterbox border


class BridgeError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


# --------------------------------------------------------------------------- letterbox


@dataclass(frozen=True)
class Letterbox:
    """How a frame was fitted into the model's input: scaled by `ratio`, then shifted by
    (`left`, `top`) pixels of padding."""

    ratio: float
    left: int
    top: int
    width: int  # the original frame's size, for clipping
    height: int


def letterbox_params(width: int, height: int, in_w: int, in_h: int) -> tuple[Letterbox, int, int]:
    """The scale and padding that fit a width×height frame into in_w×in_h with its aspect
    kept and the image centred; also returns the resized size (before padding)."""
    ratio = min(in_w / width, in_h / height)
    new_w = min(in_w, max(1, int(round(width * ratio))))
    new_h = min(in_h, max(1, int(round(height * ratio))))
    left = (in_w - new_w) // 2
    top = (in_h - new_h) // 2
    return Letterbox(ratio, left, top, width, height), new_w, new_h


def letterbox(frame: np.ndarray, in_w: int, in_h: int) -> tuple[np.ndarray, Letterbox]:
    """Resizes `frame` (H×W×3) into an in_h×in_w image, aspect kept, padded with grey."""
    import cv2

    h, w = frame.shape[:2]
    lb, new_w, new_h = letterbox_params(w, h, in_w, in_h)
    if (new_w, new_h) != (w, h):
        frame = cv2.resize(frame, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    out = np.full((in_h, in_w, 3), PAD_VALUE, dtype=np.uint8)
    out[lb.top:lb.top + new_h, lb.left:lb.left + new_w] = frame
    return out, lb


def unletterbox(boxes: np.ndarray, lb: Letterbox) -> np.ndarray:
    """Maps x0,y0,x1,y1 boxes (N×4) from the model's input pixels back to the original
    frame's pixels, clipped to the frame."""
    out = np.empty_like(boxes, dtype=np.float64)
    out[:, [0, 2]] = (boxes[:, [0, 2]] - lb.left) / lb.ratio
    out[:, [1, 3]] = (boxes[:, [1, 3]] - lb.top) / lb.ratio
    out[:, [0, 2]] = np.clip(out[:, [0, 2]], 0.0, lb.width)
    out[:, [1, 3]] = np.clip(out[:, [1, 3]], 0.0, lb.height)
    return out


# --------------------------------------------------------------------------- NMS


def iou_one_to_many(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Intersection over union of one x0,y0,x1,y1 box with each row of `boxes`."""
    ix0 = np.maximum(box[0], boxes[:, 0])
    iy0 = np.maximum(box[1], boxes[:, 1])
    ix1 = np.minimum(box[2], boxes[:, 2])
    iy1 = np.minimum(box[3], boxes[:, 3])
    inter = np.clip(ix1 - ix0, 0, None) * np.clip(iy1 - iy0, 0, None)
    area = max(box[2] - box[0], 0) * max(box[3] - box[1], 0)
    areas = np.clip(boxes[:, 2] - boxes[:, 0], 0, None) * np.clip(boxes[:, 3] - boxes[:, 1], 0, None)
    union = area + areas - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float,
        max_keep: int | None = None) -> np.ndarray:
    """Greedy NMS: indices of the boxes kept, highest score first. A box is suppressed by
    a kept box of higher score whose IoU with it is above `iou_threshold`. Stops after
    `max_keep` boxes (the rest could only come after them): one pass per kept box, so a
    frame with thousands of candidates costs max_keep passes, not thousands."""
    order = np.argsort(-scores, kind="stable")
    keep = []
    while order.size and (max_keep is None or len(keep) < max_keep):
        i = order[0]
        keep.append(i)
        rest = order[1:]
        order = rest[iou_one_to_many(boxes[i], boxes[rest]) <= iou_threshold]
    return np.array(keep, dtype=np.int64)


def nms_per_class(boxes: np.ndarray, scores: np.ndarray, classes: np.ndarray,
                  iou_threshold: float, max_keep: int | None = None) -> np.ndarray:
    """Class-aware NMS (boxes only suppress boxes of their own class): indices kept,
    highest score first. Each class is shifted to its own region of the plane, so that
    boxes of two classes never overlap, and one greedy pass does every class."""
    if len(boxes) == 0:
        return np.zeros(0, dtype=np.int64)
    span = float(np.max(np.abs(boxes))) * 2 + 1.0
    shifted = boxes + (classes.astype(np.float64) * span)[:, None]
    return nms(shifted, scores, iou_threshold, max_keep)


# --------------------------------------------------------------------------- model output


def feature_axis(shape: tuple, nc: int) -> int:
    """Which axis (1 or 2) of a [1, A, B] output holds the 4 + nc features, or a
    BridgeError that says what was expected."""
    want = 4 + nc
    if len(shape) != 3 or shape[0] != 1:
        raise BridgeError(
            f"unexpected model output shape {list(shape)}: expected the YOLOv8/v11 layout "
            f"[1, 4 + classes, boxes] or [1, boxes, 4 + classes] (4 + {nc} = {want} here)")
    a, b = shape[1], shape[2]
    if a == want:
        return 1
    if b == want:
        return 2
    hint = ""
    if want + 1 in (a, b):
        hint = (" — one more column than that: this looks like a YOLOv5-style output with an "
                "objectness score, which this bridge does not read")
    elif nc == len(COCO_NAMES):
        hint = " — if the model has other classes than COCO's, give --names FILE (one per line)"
    raise BridgeError(
        f"unexpected model output shape {list(shape)}: neither axis is 4 + {nc} classes = "
        f"{want}{hint}")


def decode(output: np.ndarray, nc: int, score_threshold: float,
           wanted: set[int] | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """YOLOv8/v11 raw output → (x0,y0,x1,y1 boxes in input pixels, scores, class indices)
    of the boxes whose best class score reaches `score_threshold` and whose class is
    wanted (None = all)."""
    pred = output[0] if feature_axis(output.shape, nc) == 1 else output[0].T  # (4 + nc, N)
    pred = pred.astype(np.float32, copy=False)
    cls_scores = pred[4:]
    classes = np.argmax(cls_scores, axis=0)
    scores = cls_scores[classes, np.arange(cls_scores.shape[1])]
    mask = scores >= score_threshold
    if wanted is not None:
        mask &= np.isin(classes, list(wanted))
    cx, cy, w, h = pred[0, mask], pred[1, mask], pred[2, mask], pred[3, mask]
    boxes = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1)
    ok = np.isfinite(boxes).all(axis=1) & np.isfinite(scores[mask])
    return boxes[ok], scores[mask][ok], classes[mask][ok]


# --------------------------------------------------------------------------- names and classes


def load_names(path: str) -> list[str]:
    """Class names, one per line (blank lines and lines starting with # skipped)."""
    try:
        with open(path, encoding="utf-8") as f:
            names = [ln.strip() for ln in f if ln.strip() and not ln.lstrip().startswith("#")]
    except OSError as e:
        raise BridgeError(f"--names {path}: {e.strerror or e}") from None
    if not names:
        raise BridgeError(f"--names {path}: no class names in the file")
    return names


def names_from_metadata(meta: dict[str, str]) -> list[str] | None:
    """The class names an ultralytics export stores in the model's metadata
    (`names`: "{0: 'person', 1: 'bicycle', ...}"), or None."""
    raw = meta.get("names")
    if not raw:
        return None
    try:
        value = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        return None
    if isinstance(value, dict):
        try:
            keys = sorted(int(k) for k in value)
        except (TypeError, ValueError):
            return None
        if keys != list(range(len(keys))):
            return None
        return [str(value[k] if k in value else value[str(k)]) for k in keys]
    if isinstance(value, (list, tuple)):
        return [str(v) for v in value]
    return None


def parse_classes(spec: str | None, names: list[str]) -> set[int] | None:
    """--classes "car,truck" or "2,7" (or a mix) → a set of class indices; None = all."""
    if spec is None or not spec.strip():
        return None
    wanted = set()
    for item in (s.strip() for s in spec.split(",")):
        if not item:
            continue
        if item.isdigit():
            i = int(item)
            if i >= len(names):
                raise BridgeError(f"--classes: index {i} is out of range, the model has "
                                  f"{len(names)} classes (0..{len(names) - 1})")
            wanted.add(i)
        elif item in names:
            wanted.add(names.index(item))
        else:
            raise BridgeError(f"--classes: no class named {item!r} (the names are "
                              f"{', '.join(names[:10])}{', …' if len(names) > 10 else ''})")
    return wanted


# --------------------------------------------------------------------------- --send


def parse_send(spec: str) -> tuple:
    """udp:HOST:PORT (HOST a name, an IPv4 address or [IPv6]) → a sockaddr for sendto,
    with its address family first: (family, sockaddr)."""
    kind, sep, rest = spec.partition(":")
    if kind != "udp" or not sep:
        raise BridgeError(f"--send {spec!r}: expected udp:HOST:PORT, e.g. udp:127.0.0.1:14600")
    host, sep, port_s = rest.rpartition(":")
    if not sep or not host or not port_s:
        raise BridgeError(f"--send {spec!r}: expected udp:HOST:PORT, e.g. udp:127.0.0.1:14600")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if not port_s.isdigit() or not 1 <= int(port_s) <= 65535:
        raise BridgeError(f"--send {spec!r}: port {port_s!r} is not a number in 1..65535")
    try:
        infos = socket.getaddrinfo(host, int(port_s), type=socket.SOCK_DGRAM)
    except socket.gaierror as e:
        raise BridgeError(f"--send {spec!r}: cannot resolve {host!r}: {e.strerror}") from None
    family, _, _, _, sockaddr = infos[0]
    return family, sockaddr


# --------------------------------------------------------------------------- capture


def open_capture(source: str):
    """A cv2.VideoCapture for a camera index ("0"), a video file, a URL (rtsp://, http://)
    or a GStreamer pipeline (anything with a "!"); a BridgeError if it cannot be opened.
    Returns (capture, live) where live is False for a file."""
    import cv2

    if source.isdigit():
        cap = cv2.VideoCapture(int(source))
        what, live = f"camera {source}", True
        if cap.isOpened():
            # Keep the driver's queue short so the frame grabbed is the newest one and the
            # time stamped at the grab is close to its exposure.
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
    elif "!" in source:
        if not re.search(r"GStreamer:\s*YES", cv2.getBuildInformation()):
            raise BridgeError(
                "--source looks like a GStreamer pipeline, but this OpenCV has no GStreamer "
                "backend (the opencv-python-headless wheel has none): use an OpenCV built "
                "with GStreamer (a distribution's or JetPack's python3-opencv), or an RTSP URL")
        cap = cv2.VideoCapture(source, cv2.CAP_GSTREAMER)
        what, live = "GStreamer pipeline", True
    elif "://" in source:
        cap = cv2.VideoCapture(source, cv2.CAP_FFMPEG)
        what, live = source, True
    else:
        if not os.path.exists(source):
            raise BridgeError(f"--source {source}: no such file (a camera is given by its "
                              f"index, e.g. --source 0)")
        cap = cv2.VideoCapture(source)
        what, live = f"video file {source}", False
    if not cap.isOpened():
        raise BridgeError(f"cannot open the capture: {what}")
    return cap, live


# --------------------------------------------------------------------------- detector


class Detector:
    """An ONNX YOLOv8/v11 model with its pre- and post-processing."""

    def __init__(self, model: str, names: list[str] | None, imgsz: tuple[int, int],
                 threads: int = 0):
        import onnxruntime as ort

        if not os.path.isfile(model):
            raise BridgeError(f"--model {model}: no such file")
        opts = ort.SessionOptions()
        if threads > 0:
            opts.intra_op_num_threads = threads
            opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise BridgeError(f"--model {model}: ONNX Runtime cannot load it: {first}") from None

        inputs = self.session.get_inputs()
        if len(inputs) != 1:
            raise BridgeError(f"--model {model}: expected one input (an image), it has {len(inputs)}")
        inp = inputs[0]
        self.input_name = inp.name
        shape = list(inp.shape)
        if len(shape) != 4 or (isinstance(shape[1], int) and shape[1] != 3):
            raise BridgeError(f"--model {model}: unexpected input shape {shape}, expected "
                              f"[1, 3, height, width]")
        h, w = shape[2], shape[3]
        # A static input size is the model's; a dynamic one takes --imgsz.
        self.in_h = h if isinstance(h, int) and h > 0 else imgsz[0]
        self.in_w = w if isinstance(w, int) and w > 0 else imgsz[1]
        self.input_dtype = np.float16 if inp.type == "tensor(float16)" else np.float32

        meta = self.session.get_modelmeta().custom_metadata_map or {}
        self.names_source = "--names"
        if names is None:
            names = names_from_metadata(meta)
            self.names_source = "the model's metadata"
        if names is None:
            names = COCO_NAMES
            self.names_source = "COCO (the default)"
        self.names = names

        # One inference on a grey image: the output's shape is checked here, before the
        # capture opens, rather than on the first frame.
        try:
            out = self._infer(np.full((1, 3, self.in_h, self.in_w), PAD_VALUE / 255,
                                      dtype=self.input_dtype))
        except Exception as e:  # e.g. an input that is not a float image
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise BridgeError(f"--model {model}: a first inference on a "
                              f"{self.in_w}x{self.in_h} image failed: {first}") from None
        try:
            self.layout_axis = feature_axis(out.shape, len(self.names))
        except BridgeError as e:
            raise BridgeError(f"--model {model}: {e} (class names from {self.names_source})") from None

    def _infer(self, blob: np.ndarray) -> np.ndarray:
        return np.asarray(self.session.run(None, {self.input_name: blob})[0])

    def detect(self, frame: np.ndarray, score_threshold: float, iou_threshold: float,
               wanted: set[int] | None, max_det: int) -> tuple[list[dict], float]:
        """Boxes of one BGR frame as datagram items, and the inference time in seconds."""
        img, lb = letterbox(frame, self.in_w, self.in_h)
        blob = (img[:, :, ::-1].transpose(2, 0, 1)[None] / 255.0).astype(self.input_dtype)
        t0 = time.perf_counter()
        out = self._infer(blob)
        infer_s = time.perf_counter() - t0
        boxes, scores, classes = decode(out, len(self.names), score_threshold, wanted)
        if len(boxes) == 0:
            return [], infer_s
        boxes = unletterbox(boxes, lb)
        # Boxes that lay wholly in the padding have no area left after clipping.
        ok = (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
        boxes, scores, classes = boxes[ok], scores[ok], classes[ok]
        keep = nms_per_class(boxes, scores, classes, iou_threshold, max_det)
        dets = [{"x0": round(float(boxes[i, 0]), 2), "y0": round(float(boxes[i, 1]), 2),
                 "x1": round(float(boxes[i, 2]), 2), "y1": round(float(boxes[i, 3]), 2),
                 "score": round(float(scores[i]), 4), "class": self.names[int(classes[i])]}
                for i in keep]
        return dets, infer_s


def datagram(t: float, width: int, height: int, dets: list[dict]) -> bytes:
    """One frame as boxtrack's JSON datagram (docs/detection.md)."""
    return json.dumps({"t": t, "w": width, "h": height, "detections": dets},
                      separators=(",", ":")).encode()


def draw(frame: np.ndarray, dets: list[dict]) -> np.ndarray:
    """The frame with its boxes drawn (for --show)."""
    import cv2

    for d in dets:
        p0 = (int(round(d["x0"])), int(round(d["y0"])))
        p1 = (int(round(d["x1"])), int(round(d["y1"])))
        cv2.rectangle(frame, p0, p1, (0, 255, 0), 2)
        label = f'{d["class"]} {d["score"]:.2f}'
        cv2.putText(frame, label, (p0[0], max(p0[1] - 4, 12)), cv2.FONT_HERSHEY_SIMPLEX,
                    0.5, (0, 255, 0), 1, cv2.LINE_AA)
    return frame


# --------------------------------------------------------------------------- main


def parse_imgsz(s: str) -> tuple[int, int]:
    """--imgsz 640 or 480x640 (height x width) → (height, width)."""
    try:
        parts = [int(p) for p in s.lower().split("x")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{s!r}: expected N or HxW") from None
    if len(parts) == 1:
        parts *= 2
    if len(parts) != 2 or min(parts) <= 0:
        raise argparse.ArgumentTypeError(f"{s!r}: expected N or HxW")
    return parts[0], parts[1]


def unit_interval(s: str) -> float:
    v = float(s)
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"{s}: expected a number in [0, 1]")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="yolo_udp.py",
        description="Run a YOLOv8/v11 ONNX model on a camera or video and send the boxes "
                    "to boxtrack over UDP (docs/detection.md).")
    p.add_argument("--model", required=True, help="the YOLO model exported to ONNX")
    p.add_argument("--source", default="0",
                   help="camera index (0), video file, RTSP/HTTP URL or GStreamer pipeline "
                        "(default 0)")
    p.add_argument("--send", default="udp:127.0.0.1:14600",
                   help="where boxtrack listens, udp:HOST:PORT (default udp:127.0.0.1:14600)")
    p.add_argument("--names", help="class names, one per line (default: the model's "
                                   "metadata, else COCO's 80)")
    p.add_argument("--classes", help="only these classes, by name or index: car,truck or 2,7 "
                                     "(default all)")
    p.add_argument("--score", type=unit_interval, default=0.25,
                   help="minimum class score (default 0.25)")
    p.add_argument("--iou", type=unit_interval, default=0.45,
                   help="NMS IoU threshold, per class (default 0.45)")
    p.add_argument("--max-det", type=int, default=100,
                   help="at most this many boxes per frame (default 100)")
    p.add_argument("--imgsz", type=parse_imgsz, default=(640, 640),
                   help="input size for a model with a dynamic input, N or HxW (default "
                        "640); a fixed input size is the model's own")
    p.add_argument("--threads", type=int, default=0,
                   help="ONNX Runtime threads (default 0: its own choice)")
    p.add_argument("--show", action="store_true",
                   help="draw the boxes in a window (needs an OpenCV with GUI: "
                        "opencv-python, not -headless); q or Esc quits")
    p.add_argument("--stats-every", type=float, default=5.0, metavar="S",
                   help="print frame rate and inference time to stderr every S seconds "
                        "(default 5; 0 = only at the end)")
    return p


def log(msg: str) -> None:
    print(f"yolo_udp: {msg}", file=sys.stderr, flush=True)


class Stats:
    """Frame rate and inference time over the last interval, and totals."""

    def __init__(self):
        self.start = self.mark = time.monotonic()
        self.frames = self.total_frames = self.boxes = self.send_errors = 0
        self.infer: list[float] = []

    def add(self, infer_s: float, n_boxes: int) -> None:
        self.frames += 1
        self.total_frames += 1
        self.boxes += n_boxes
        self.infer.append(infer_s)

    def line(self) -> str:
        now = time.monotonic()
        dt = max(now - self.mark, 1e-9)
        inf = np.array(self.infer) * 1e3 if self.infer else np.zeros(1)
        s = (f"{self.frames / dt:.1f} fps, inference {np.median(inf):.1f} ms median / "
             f"{inf.max():.1f} ms max, {self.boxes / max(self.frames, 1):.2f} boxes/frame, "
             f"{self.total_frames} frames sent")
        if self.send_errors:
            s += f", {self.send_errors} send errors"
        self.mark, self.frames, self.boxes, self.infer = now, 0, 0, []
        return s


def run(args: argparse.Namespace) -> int:
    family, sockaddr = parse_send(args.send)
    names = load_names(args.names) if args.names else None
    if args.max_det < 1:
        raise BridgeError("--max-det must be at least 1")
    det = Detector(args.model, names, args.imgsz, args.threads)
    wanted = parse_classes(args.classes, det.names)
    if args.show:
        import cv2
        try:
            cv2.namedWindow("yolo_udp", cv2.WINDOW_NORMAL)
        except cv2.error:
            raise BridgeError("--show needs an OpenCV with GUI support: install opencv-python "
                              "instead of opencv-python-headless") from None
    cap, live = open_capture(args.source)
    sock = socket.socket(family, socket.SOCK_DGRAM)

    stop = []
    def on_signal(signum, _frame):
        stop.append(signum)
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    log(f"model {args.model} ({det.in_w}x{det.in_h} input, {len(det.names)} classes from "
        f"{det.names_source}), source {args.source}, sending to {args.send}")
    stats = Stats()
    status = 0
    last_send_warn = -math.inf
    try:
        while not stop:
            if not cap.grab():
                if live:
                    log("the capture stopped delivering frames")
                    status = 1
                break
            t = time.time()  # capture time: right after the grab, before decoding
            ok, frame = cap.retrieve()
            if not ok or frame is None:
                if live:
                    log("the capture returned a frame it could not decode")
                    status = 1
                break
            if frame.ndim == 2 or frame.shape[2] != 3:  # grey, or BGRA from some pipelines
                import cv2
                frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR if frame.ndim == 2
                                     else cv2.COLOR_BGRA2BGR)
            dets, infer_s = det.detect(frame, args.score, args.iou, wanted, args.max_det)
            try:
                sock.sendto(datagram(t, frame.shape[1], frame.shape[0], dets), sockaddr)
            except OSError as e:
                stats.send_errors += 1
                if time.monotonic() - last_send_warn > 5.0:
                    log(f"cannot send to {args.send}: {e.strerror or e}")
                    last_send_warn = time.monotonic()
            stats.add(infer_s, len(dets))
            if args.show:
                import cv2
                cv2.imshow("yolo_udp", draw(frame, dets))
                if cv2.waitKey(1) & 0xFF in (27, ord("q")):
                    break
            if args.stats_every > 0 and time.monotonic() - stats.mark >= args.stats_every:
                log(stats.line())
    finally:
        cap.release()
        sock.close()
        if args.show:
            import cv2
            cv2.destroyAllWindows()
    elapsed = time.monotonic() - stats.start
    log(f"done: {stats.total_frames} frames in {elapsed:.1f} s "
        f"({stats.total_frames / max(elapsed, 1e-9):.1f} fps overall); last interval: "
        f"{stats.line()}")
    return status


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except BridgeError as e:
        log(f"error: {e}")
        return 2


if __name__ == "__main__":
    sys.exit(main())
