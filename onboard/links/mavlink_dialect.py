"""The one place pymavlink is imported: MAVLink 2 wire protocol, ArduPilot dialect.

``MAVLINK20`` must be set before pymavlink is first imported (mavutil reads it at
import time); importing the dialect from here makes that order hold everywhere.
The ``ardupilotmega`` dialect includes ``common`` and knows every message a stock
ArduPilot sends, so their packets are CRC-checked instead of counted as unknown.
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

__all__ = ["mavlink2"]
