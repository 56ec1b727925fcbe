#!/usr/bin/env python3
"""Mock PX4 / ArduPilot Copter flight controller for boxtrack's SITL tests.

Entry point only; the implementation is the ``mockap`` package beside this file
(see mockap/__init__.py for what each module owns). Run with ``--help`` for the CLI.
"""

import os
import sys

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported anywhere
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from mockap.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
