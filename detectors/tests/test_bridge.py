"""yolo_udp.py end to end: the tiny ONNX model on a synthetic video, run as a subprocess
sending to a UDP socket bound here on 127.0.0.1; and its errors."""

import json
import re
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import (EXPECTED, FRAME_BRIGHT, NAMES, SCRIPT, VIDEO_H, VIDEO_W, build_model,
                      raw_output, write_video)

TIMEOUT_S = 60


@pytest.fixture
def receiver():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    yield s
    s.close()


def run_bridge(*args, send=None, timeout=TIMEOUT_S):
    cmd = [sys.executable, str(SCRIPT), "--threads", "1", *args]
    if send is not None:
        cmd += ["--send", send]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


def drain(sock):
    """Every datagram already queued on `sock`. The bridge has exited by then, and a
    datagram sent on loopback is queued before sendto returns: nothing is in flight."""
    sock.setblocking(False)
    out = []
    while True:
        try:
            out.append(json.loads(sock.recv(65536)))
        except BlockingIOError:
            return out


def check_stream(datagrams, t_before, t_after, expected=EXPECTED):
    assert len(datagrams) == len(FRAME_BRIGHT), "one datagram per frame, empty frames included"
    times = [d["t"] for d in datagrams]
    assert all(b > a for a, b in zip(times, times[1:])), f"capture times not increasing: {times}"
    assert t_before <= times[0] and times[-1] <= t_after
    for d, bright in zip(datagrams, FRAME_BRIGHT):
        assert set(d) == {"t", "w", "h", "detections"}
        assert (d["w"], d["h"]) == (VIDEO_W, VIDEO_H)
        if not bright:
            assert d["detections"] == []
            continue
        got = d["detections"]
        assert [b["class"] for b in got] == [b["class"] for b in expected]
        for g, e in zip(got, expected):
            assert set(g) == {"x0", "y0", "x1", "y1", "score", "class"}  # no id: no tracking
            for k in ("x0", "y0", "x1", "y1", "score"):
                assert g[k] == pytest.approx(e[k], abs=0.01), (k, g, e)


def test_video_to_udp_standard_layout(tmp_path, video, names_file, receiver):
    """[1, 4 + nc, N] output, names from --names, classes by name: the boxes that arrive are
    the model's after the letterbox inverse, the clip, NMS, --score and --classes."""
    model = build_model(tmp_path / "tiny.onnx", raw_output())
    port = receiver.getsockname()[1]
    t_before = time.time()
    r = run_bridge("--model", str(model), "--source", str(video), "--names", str(names_file),
                   "--classes", "car,truck", "--score", "0.3", send=f"udp:127.0.0.1:{port}")
    t_after = time.time()
    assert r.returncode == 0, r.stderr
    check_stream(drain(receiver), t_before, t_after)
    assert f"done: {len(FRAME_BRIGHT)} frames" in r.stderr
    assert "fps" in r.stderr and "inference" in r.stderr


def test_video_to_udp_transposed_layout_metadata_names(tmp_path, video, receiver):
    """[1, N, 4 + nc] output, names from the model's metadata (as an ultralytics export
    writes them), classes by index."""
    meta = repr({i: n for i, n in enumerate(NAMES)})
    model = build_model(tmp_path / "tiny_t.onnx", raw_output(transposed=True), names_metadata=meta)
    port = receiver.getsockname()[1]
    t_before = time.time()
    r = run_bridge("--model", str(model), "--source", str(video), "--classes", "0,2",
                   "--score", "0.3", "--stats-every", "1e-9", send=f"udp:127.0.0.1:{port}")
    t_after = time.time()
    assert r.returncode == 0, r.stderr
    assert "classes from the model's metadata" in r.stderr
    check_stream(drain(receiver), t_before, t_after)
    # A stats line after every frame at that interval (plus the summary at the end).
    stats = [ln for ln in r.stderr.splitlines() if " fps, inference " in ln]
    assert len(stats) == len(FRAME_BRIGHT) + 1, r.stderr


def test_fp16_input(tmp_path, video, names_file, receiver):
    """A model with an FP16 input (an export with half=True) is fed FP16."""
    model = build_model(tmp_path / "half.onnx", raw_output(), fp16=True)
    port = receiver.getsockname()[1]
    r = run_bridge("--model", str(model), "--source", str(video), "--names", str(names_file),
                   "--classes", "car,truck", "--score", "0.3", send=f"udp:127.0.0.1:{port}")
    assert r.returncode == 0, r.stderr
    check_stream(drain(receiver), 0, time.time())


def test_sigterm_stops_cleanly_between_frames(tmp_path, names_file, receiver):
    """SIGTERM (systemd's stop) once the first datagram has arrived: exit 0 with the
    summary, every frame it processed sent whole and in order."""
    n = 1500
    video = write_video(tmp_path / "long.avi", bright=[True] * n)
    model = build_model(tmp_path / "tiny.onnx", raw_output())
    port = receiver.getsockname()[1]
    proc = subprocess.Popen(
        [sys.executable, str(SCRIPT), "--threads", "1", "--model", str(model), "--source",
         str(video), "--names", str(names_file), "--classes", "car,truck", "--score", "0.3",
         "--send", f"udp:127.0.0.1:{port}"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        receiver.settimeout(TIMEOUT_S)
        first = json.loads(receiver.recv(65536))
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, stderr
    rest = drain(receiver)
    assert 1 + len(rest) < n, "stopped before the end of the file"
    assert f"done: {1 + len(rest)} frames" in stderr
    times = [d["t"] for d in [first, *rest]]
    assert all(b > a for a, b in zip(times, times[1:]))
    assert all(len(d["detections"]) == len(EXPECTED) for d in [first, *rest])


def test_without_filters_every_class_and_the_default_score(tmp_path, video, names_file, receiver):
    """No --classes: the person comes out too; the default --score 0.25 still removes the
    0.10 car."""
    model = build_model(tmp_path / "tiny.onnx", raw_output())
    port = receiver.getsockname()[1]
    r = run_bridge("--model", str(model), "--source", str(video), "--names", str(names_file),
                   send=f"udp:127.0.0.1:{port}")
    assert r.returncode == 0, r.stderr
    person = {"x0": 200.0, "y0": 110.0, "x1": 300.0, "y1": 210.0, "score": 0.95, "class": "person"}
    check_stream(drain(receiver), 0, time.time(), expected=[person, *EXPECTED])


def test_a_dynamic_input_size_takes_imgsz(tmp_path, video, names_file, receiver):
    """A model exported with dynamic axes gets its input size from --imgsz."""
    model = build_model(tmp_path / "dyn.onnx", raw_output(), in_shape=("batch", 3, "h", "w"))
    port = receiver.getsockname()[1]
    r = run_bridge("--model", str(model), "--source", str(video), "--names", str(names_file),
                   "--classes", "car,truck", "--score", "0.3", "--imgsz", "64",
                   send=f"udp:127.0.0.1:{port}")
    assert r.returncode == 0, r.stderr
    assert "64x64 input" in r.stderr
    check_stream(drain(receiver), 0, time.time())


# --------------------------------------------------------------------------- errors


def assert_error(r, *fragments):
    assert r.returncode == 2, (r.returncode, r.stderr)
    line = r.stderr.strip().splitlines()[-1]
    assert line.startswith("yolo_udp: error: "), r.stderr
    for f in fragments:
        assert f in line, (f, line)
    assert "Traceback" not in r.stderr


def test_error_bad_model_path(tmp_path, video):
    assert_error(run_bridge("--model", str(tmp_path / "missing.onnx"), "--source", str(video)),
                 "missing.onnx: no such file")


def test_error_model_not_onnx(tmp_path, video):
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"this is not a model")
    assert_error(run_bridge("--model", str(junk), "--source", str(video)),
                 "ONNX Runtime cannot load it")


def test_error_unexpected_output_shape(tmp_path, video, names_file):
    flat = build_model(tmp_path / "flat.onnx", np.zeros((1, 56), np.float32))
    assert_error(run_bridge("--model", str(flat), "--source", str(video), "--names", str(names_file)),
                 "unexpected model output shape [1, 56]")
    # The right rank but neither axis 4 + 3 classes.
    wrong = build_model(tmp_path / "wrong.onnx", np.zeros((1, 9, 20), np.float32))
    assert_error(run_bridge("--model", str(wrong), "--source", str(video), "--names", str(names_file)),
                 "[1, 9, 20]", "4 + 3 classes = 7", "class names from --names")
    # A YOLOv8 model with another class count than the COCO default, and no --names.
    assert_error(run_bridge("--model", str(build_model(tmp_path / "std.onnx", raw_output())),
                            "--source", str(video)),
                 "[1, 7, 8]", "--names FILE", "COCO (the default)")


def test_error_capture_cannot_be_opened(tmp_path):
    model = str(build_model(tmp_path / "tiny.onnx", raw_output()))
    names = tmp_path / "n.txt"
    names.write_text("\n".join(NAMES))
    assert_error(run_bridge("--model", model, "--names", str(names),
                            "--source", str(tmp_path / "nope.avi")), "nope.avi: no such file")
    not_video = tmp_path / "notes.avi"
    not_video.write_text("not a video")
    assert_error(run_bridge("--model", model, "--names", str(names), "--source", str(not_video)),
                 "cannot open the capture: video file")
    assert_error(run_bridge("--model", model, "--names", str(names),
                            "--source", "videotestsrc ! appsink"), "GStreamer")


@pytest.mark.parametrize("send,msg", [
    ("127.0.0.1:14600", "expected udp:HOST:PORT"),
    ("udp:127.0.0.1:99999", "not a number in 1..65535"),
    ("udp:127.0.0.1", "expected udp:HOST:PORT"),
])
def test_error_bad_send_address(tmp_path, video, send, msg):
    model = build_model(tmp_path / "tiny.onnx", raw_output())
    assert_error(run_bridge("--model", str(model), "--source", str(video), send=send), msg)


def test_error_classes_and_show_without_gui(tmp_path, video, names_file):
    model = str(build_model(tmp_path / "tiny.onnx", raw_output()))
    assert_error(run_bridge("--model", model, "--source", str(video), "--names", str(names_file),
                            "--classes", "bus"), "no class named 'bus'")
    import cv2
    if re.search(r"GUI:\s*NONE", cv2.getBuildInformation()):
        assert_error(run_bridge("--model", model, "--source", str(video), "--names",
                                str(names_file), "--show"), "--show needs an OpenCV with GUI")
