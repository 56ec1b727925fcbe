"""The MAVLink dialect used by the mock: MAVLink 2 framing, ardupilotmega messages.

``MAVLINK20=1`` is set before pymavlink is imported (pymavlink reads it at import time),
and the v20 ardupilotmega module is imported directly, so the Rust side's messages decode
whatever the environment says. Everything else imports ``mavlink`` from here.
"""

import os

os.environ["MAVLINK20"] = "1"

from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

__all__ = ["mavlink", "new_codec"]


def new_codec(src_system: int, src_component: int) -> "mavlink.MAVLink":
    """A MAVLink encoder/decoder with no file: we move the bytes ourselves.

    robust_parsing makes garbage and bad-CRC frames come out as BAD_DATA instead of
    raising, which is what a flight controller's parser does (drop and resync).
    """
    codec = mavlink.MAVLink(None, srcSystem=src_system, srcComponent=src_component)
    codec.robust_parsing = True
    return codec
