"""`boxtrack doctor` against the mock autopilot, both flavours.

A mis-set parameter (the mock's `--param NAME=VALUE`) must be a ✘ with its fix and make the
exit code 1; a correctly set vehicle with a detector sending must be all ✔ (exit 0); no
parameter may be written (the mock records every PARAM_SET it gets in --log-commands).
"""

from __future__ import annotations

import json
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest

from e2e import boxtrack_bin
from harness import free_udp_port

ROOT = Path(__file__).resolve().parents[2]


class Detector:
    """Sends the documented detection datagram at 20 Hz, 30 ms old, until stopped."""

    def __init__(self, port: int):
        self.port = port
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        while not self.stop.is_set():
            d = {"t": time.time() - 0.03, "w": 640, "h": 480,
                 "detections": [{"x0": 161, "y0": 188, "x1": 480, "y1": 292, "score": 0.9, "class": "car"}]}
            s.sendto(json.dumps(d).encode(), ("127.0.0.1", self.port))
            time.sleep(0.05)
        s.close()

    def close(self):
        self.stop.set()
        self.thread.join(2)


def doctor(mock, config: str, detector: bool = True):
    det_port = free_udp_port()
    d = Detector(det_port) if detector else None
    try:
        out = subprocess.run(
            [boxtrack_bin(), "doctor", "--config", str(ROOT / "configs" / config),
             "--link", f"udpout:127.0.0.1:{mock.companion_port}",
             "--detections", f"udp:127.0.0.1:{det_port}", "--detection-s", "2"],
            capture_output=True, text=True, timeout=60)
    finally:
        if d:
            d.close()
    print(out.stdout)
    lines = {l.split(":")[0][2:]: l for l in out.stdout.splitlines() if l[:1] in "✔✘"}
    return out, lines


def no_param_written(mock):
    path = Path(mock.log_commands)
    log = path.read_text() if path.exists() else ""
    assert "PARAM_SET" not in log, log


@pytest.mark.parametrize("autopilot,config,bad,value,fix", [
    ("px4", "px4.toml", "COM_OBL_RC_ACT", "7", "param set COM_OBL_RC_ACT 5"),
    ("ardupilot", "ardupilot.toml", "SERIAL2_PROTOCOL", "1", "param set SERIAL2_PROTOCOL 2"),
])
def test_doctor_catches_a_mis_set_parameter(mock, autopilot, config, bad, value, fix):
    extra = ["--param", "FS_GCS_ENABLE=1"] if autopilot == "ardupilot" else []
    m = mock("--param", f"{bad}={value}", *extra, autopilot=autopilot, log_commands=True)
    out, lines = doctor(m, config)
    assert out.returncode == 1, out.stdout + out.stderr
    assert lines[bad].startswith("✘"), out.stdout
    assert fix in out.stdout
    failed = [k for k, l in lines.items() if l.startswith("✘")]
    assert failed == [bad], out.stdout
    assert "8 of 9 checks passed" in out.stdout or "of 9 checks passed" in out.stdout
    assert "firmware" in lines["autopilot"]
    no_param_written(m)


@pytest.mark.parametrize("autopilot,config", [("px4", "px4.toml"), ("ardupilot", "ardupilot.toml")])
def test_doctor_passes_a_well_set_vehicle(mock, autopilot, config):
    extra = ["--param", "FS_GCS_ENABLE=1"] if autopilot == "ardupilot" else []
    m = mock(*extra, autopilot=autopilot, log_commands=True)
    out, lines = doctor(m, config)
    assert out.returncode == 0, out.stdout + out.stderr
    assert all(l.startswith("✔") for l in lines.values()), out.stdout
    assert {"autopilot", "timesync", "telemetry", "detections"} <= set(lines)
    assert "ready to fly" in out.stdout
    no_param_written(m)


def test_doctor_says_when_nothing_arrives(mock):
    m = mock(autopilot="ardupilot")  # FS_GCS_ENABLE is 0, ArduPilot's default
    out, lines = doctor(m, "ardupilot.toml", detector=False)
    assert out.returncode == 1
    assert lines["FS_GCS_ENABLE"].startswith("✘")
    assert lines["detections"].startswith("✘") and "nothing on udp:127.0.0.1:" in lines["detections"]
    assert "fix: start the detector" in out.stdout
