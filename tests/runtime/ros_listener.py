"""A ROS 2 node of its own process that listens to the monitor's topics until SIGTERM, then prints one JSON line.

``python tests/runtime/ros_listener.py TRUCKS READY_FILE`` (READY_FILE is written once it listens) — run by the
monitor tests as the user's RViz or Foxglove would be: another process, found by ROS 2 discovery on this host.
"""

from __future__ import annotations

import json
import math
import signal
import sys
from pathlib import Path
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.qos import DurabilityPolicy, QoSProfile
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import String
from tf2_msgs.msg import TFMessage
from visualization_msgs.msg import MarkerArray


def main(trucks: int, ready: str) -> None:
    stop = [False]
    signal.signal(signal.SIGTERM, lambda *_: stop.__setitem__(0, True))
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("coophaul_test_listener")
    out: dict[str, Any] = {"odom": {}, "tf": {}, "actions": {}, "diagnostics": 0, "levels": {}, "markers": 0,
                           "marker_namespaces": [], "node_names": [],
                           "bbox": [math.inf, math.inf, -math.inf, -math.inf]}

    def on_odom(truck: int) -> Any:
        def f(m: Odometry) -> None:
            p, q = m.pose.pose.position, m.pose.pose.orientation
            o = out["odom"].setdefault(str(truck), {"n": 0})
            o.update(n=o["n"] + 1, x=p.x, y=p.y, yaw=2.0 * math.atan2(q.z, q.w), frame=m.header.frame_id,
                     child=m.child_frame_id)
            b = out["bbox"]
            b[:] = [min(b[0], p.x), min(b[1], p.y), max(b[2], p.x), max(b[3], p.y)]
        return f

    def on_tf(m: TFMessage) -> None:
        for t in m.transforms:
            p, q = t.transform.translation, t.transform.rotation
            o = out["tf"].setdefault(t.child_frame_id, {"n": 0})
            o.update(n=o["n"] + 1, parent=t.header.frame_id, x=p.x, y=p.y, z=p.z, yaw=2.0 * math.atan2(q.z, q.w))

    def on_action(truck: int) -> Any:
        return lambda m: out["actions"].setdefault(str(truck), []).append(m.data)

    def on_diag(m: DiagnosticArray) -> None:
        out["diagnostics"] += 1
        for s in m.status:
            out["levels"].setdefault(s.name, set()).add(int.from_bytes(s.level, "little") if isinstance(s.level, bytes)
                                                        else int(s.level))

    def on_markers(m: MarkerArray) -> None:
        out["markers"] += 1
        out["marker_namespaces"] = sorted({k.ns for k in m.markers})
        out["node_names"] = sorted(k.text for k in m.markers if k.ns == "node_names")

    for t in range(trucks):
        node.create_subscription(Odometry, f"/truck_{t}/odom", on_odom(t), 50)
        node.create_subscription(String, f"/truck_{t}/action", on_action(t), 50)
    node.create_subscription(TFMessage, "/tf", on_tf, 100)
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
    node.create_subscription(MarkerArray, "/site/markers", on_markers,
                             QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    Path(ready).write_text("listening\n")  # the test starts the fleet once this exists
    while not stop[0]:
        rclpy.spin_once(node, timeout_sec=0.05)
    out["levels"] = {k: sorted(v) for k, v in out["levels"].items()}
    print(json.dumps(out), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    main(int(sys.argv[1]), sys.argv[2])
