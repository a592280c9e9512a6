"""A stock ground station: pymavlink's mavutil and nothing of coophaul, as a user's own script would be.

``python stock_gcs.py PORT KEY_HEX`` talks signed MAVLink 2 to a firmware port on 127.0.0.1:PORT: waits for
its HEARTBEAT, sets GUIDED, arms and waits for the ACK and the armed HEARTBEAT, counts LOCAL_POSITION_NED
and GLOBAL_POSITION_INT for two seconds, asks for something the firmware does not do, disarms, and prints
what it saw as one JSON line.
"""

import json
import os
import sys
import time

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil

WATCH_S = 2.0


def ack(conn, command):
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        m = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5)
        if m is not None and m.command == command:
            return m.result
    return None


def wait_armed(conn, armed):
    """Whether the firmware's HEARTBEAT says ``armed`` within 3 s."""
    deadline = time.monotonic() + 3.0
    while bool(conn.motors_armed()) != armed and time.monotonic() < deadline:
        conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
    return bool(conn.motors_armed()) == armed


def main() -> None:
    port, key = int(sys.argv[1]), bytes.fromhex(sys.argv[2])
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190,
                                      dialect="ardupilotmega")
    conn.setup_signing(key, sign_outgoing=True)
    mav = mavutil.mavlink
    out = {}
    conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)  # the firmware answers who spoke
    hb = conn.wait_heartbeat(timeout=5)
    out["heartbeat"] = None if hb is None else {"type": hb.type, "system": hb.get_srcSystem(),
                                                "component": hb.get_srcComponent(), "custom_mode": hb.custom_mode}
    conn.mav.command_long_send(conn.target_system, conn.target_component, mav.MAV_CMD_DO_SET_MODE, 0,
                               mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 15, 0, 0, 0, 0, 0)
    out["guided_ack"] = ack(conn, mav.MAV_CMD_DO_SET_MODE)
    conn.arducopter_arm()
    out["arm_ack"] = ack(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM)
    out["armed"] = wait_armed(conn, True)
    t0 = time.monotonic()
    counts = {"LOCAL_POSITION_NED": 0, "GLOBAL_POSITION_INT": 0, "HEARTBEAT": 0}
    last = {}
    while time.monotonic() - t0 < WATCH_S:
        m = conn.recv_match(type=list(counts), blocking=True, timeout=0.2)
        if m is not None and m.get_srcComponent() == 1:
            counts[m.get_type()] += 1
            last[m.get_type()] = m.to_dict()
    out["rates_hz"] = {k: v / WATCH_S for k, v in counts.items()}
    out["last"] = last
    conn.mav.command_long_send(conn.target_system, conn.target_component,
                               mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 0, 1, 0, 0, 0, 0, 0, 0)
    out["unsupported_ack"] = ack(conn, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES)
    conn.arducopter_disarm()
    out["disarm_ack"] = ack(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM)
    out["disarmed"] = wait_armed(conn, False)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
