"""The monitor's ROS 2 node: every truck state heard on the link, published (and recorded) as it comes.

Per state: ``/truck_<id>/odom``, ``/truck_<id>/pose`` and its transform ``map`` → ``truck_<id>/base_link`` on
``/tf`` (tf2_msgs/TFMessage, as a tf2 broadcaster sends it), so that RViz (fixed frame ``map``) and Foxglove can
follow a truck; ``/truck_<id>/action`` when the action changes. At
``fleet_hz`` (and once at start): ``/site/markers`` and ``/diagnostics``. The markers' topic keeps its last
message for late subscribers (transient local), so RViz or Foxglove opened later still draws the site.

With ``estop`` the node also listens on ``/fleet/estop`` (std_msgs/Bool): true engages the e-stop on every
truck (:class:`~onboard.contract.messages.EStop` from the monitor's own source, ``estop_source``), false releases it —
only that source's latch: a truck's own, the operator console's (15) or another station's e-stop stays. An
engaged e-stop is sent again at ``fleet_hz`` while it lasts (a lost frame, a truck restarted meanwhile), a
release three times; ``/diagnostics`` carries its state.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any

import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile
from std_msgs.msg import String

from onboard.contract.messages import MONITOR_ESTOP_SOURCE, EStop, TruckState, stale_after_s
from onboard.contract.site import Site
from onboard.errors import CoophaulError
from onboard.links.base import Link

from . import ros_convert as rc
from .mcap_record import McapRecorder

MARKERS_TOPIC = "/site/markers"
DIAGNOSTICS_TOPIC = "/diagnostics"
TF_TOPIC = "/tf"
TF_QOS_DEPTH = 100  # tf2_ros's TransformBroadcaster's
ESTOP_TOPIC = "/fleet/estop"
RELEASE_REPEATS = 3


class FleetMonitor:
    """Hears ``link`` (a ground-station link: it sends nothing) and publishes on ``node``."""

    def __init__(self, node: Node, link: Link, site: Site, trucks: Sequence[int], *,
                 recorder: McapRecorder | None = None, fleet_hz: float = 2.0, estop: bool = False,
                 estop_source: int = MONITOR_ESTOP_SOURCE, clock: Callable[[], float] = time.time) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseStamped
        from nav_msgs.msg import Odometry
        from tf2_msgs.msg import TFMessage
        from visualization_msgs.msg import MarkerArray

        self.node, self.link, self.site, self.trucks = node, link, site, list(trucks)
        self.recorder, self.fleet_period_s, self.clock = recorder, 1.0 / fleet_hz, clock
        self.drawing = rc.SiteDrawing.of(site)
        self.stale_s = stale_after_s(TruckState)
        self.states: dict[int, TruckState] = {}
        self.heard_at: dict[int, float] = {}
        self._actions: dict[int, int] = {}
        self.published: Counter[str] = Counter()
        self._types = {"odom": Odometry, "pose": PoseStamped, "action": String}
        self._pubs: dict[str, Any] = {
            MARKERS_TOPIC: node.create_publisher(MarkerArray, MARKERS_TOPIC,
                                                 QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)),
            DIAGNOSTICS_TOPIC: node.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, 10),
            TF_TOPIC: node.create_publisher(TFMessage, TF_TOPIC, TF_QOS_DEPTH),
        }
        self._tf_message = TFMessage
        for truck in self.trucks:
            for leaf, msg_type in self._types.items():
                topic = rc.truck_topic(truck, leaf)
                self._pubs[topic] = node.create_publisher(msg_type, topic, 10)
        self.ignored = 0  # states of trucks not on this site
        self.link_error: str | None = None  # why the link ended the run, if it did
        self.estop_enabled, self.estop_source = estop, estop_source
        self.estop: bool | None = None  # what the operator last asked for on ESTOP_TOPIC (None: nothing yet)
        self.estops_sent = 0
        self._repeats = 0  # sends still due for the current e-stop state
        if estop:
            from std_msgs.msg import Bool

            node.create_subscription(Bool, ESTOP_TOPIC, self._on_estop, 10)

    def _on_estop(self, msg: Any) -> None:
        self.estop = bool(msg.data)
        self._repeats = RELEASE_REPEATS  # engaged: re-sent for as long as it lasts (see _send_estop)
        self._send_estop()

    def _send_estop(self) -> None:
        if self.estop is None or (not self.estop and self._repeats <= 0):
            return
        try:
            self.link.send(EStop(source=self.estop_source, engaged=self.estop))
            self.estops_sent += 1
        except CoophaulError as exc:
            self.node.get_logger().warning(f"e-stop not sent: {exc}")
        self._repeats -= 1

    def _publish(self, topic: str, msg: Any, t_s: float) -> None:
        self._pubs[topic].publish(msg)
        self.published[topic] += 1
        if self.recorder is not None:
            self.recorder.write(topic, msg, int(t_s * 1e9))

    def on_state(self, s: TruckState, t_s: float) -> None:
        if s.truck not in self.trucks:
            self.ignored += 1
            return
        self.states[s.truck], self.heard_at[s.truck] = s, t_s
        self._publish(rc.truck_topic(s.truck, "odom"), rc.odometry(s, t_s), t_s)
        self._publish(rc.truck_topic(s.truck, "pose"), rc.pose(s, t_s), t_s)
        self._publish(TF_TOPIC, self._tf_message(transforms=[rc.transform(s, t_s)]), t_s)
        if self._actions.get(s.truck) != s.action:
            self._actions[s.truck] = s.action
            self._publish(rc.truck_topic(s.truck, "action"), rc.action(self.drawing, s), t_s)

    def publish_fleet(self, t_s: float) -> None:
        ages = {k: t_s - v for k, v in self.heard_at.items()}
        stale = {k: age > self.stale_s for k, age in ages.items()}
        self._publish(MARKERS_TOPIC, rc.site_markers(self.drawing, self.states, stale, t_s), t_s)
        diag = rc.diagnostics(self.drawing, self.site, self.trucks, self.states, ages, self.stale_s, t_s)
        if self.estop_enabled:
            diag.status.append(rc.estop_status(self.estop, self.estops_sent))
        self._publish(DIAGNOSTICS_TOPIC, diag, t_s)

    def run(self, stop: threading.Event, max_seconds: float | None = None,
            progress: Callable[[FleetMonitor], None] | None = None) -> None:
        """Until ``stop`` is set, ``max_seconds`` have passed, or the link closes."""
        start = time.monotonic()
        next_fleet = start
        while not stop.is_set():
            now = time.monotonic()
            if max_seconds is not None and now - start >= max_seconds:
                return
            if now >= next_fleet:
                self.publish_fleet(self.clock())
                self._send_estop()
                next_fleet = now + self.fleet_period_s
                if progress is not None:
                    progress(self)
            if self.estop_enabled:
                rclpy.spin_once(self.node, timeout_sec=0.0)  # the operator's /fleet/estop
            try:
                msg = self.link.recv(max(0.0, min(0.05, next_fleet - time.monotonic())))
            except CoophaulError as exc:
                self.link_error = str(exc)
                return
            if type(msg) is TruckState:  # whole states: a TruckPose's speed and task are the last whole one's
                self.on_state(msg, self.clock())

    def summary(self) -> dict[str, Any]:
        return {"trucks_heard": sorted(self.states), "published": dict(sorted(self.published.items())),
                "estop": {"last": self.estop, "sent": self.estops_sent} if self.estop_enabled else None,
                "ignored_states": self.ignored, "link": self.link.stats.as_dict(),
                "recorded": None if self.recorder is None else {"path": str(self.recorder.path),
                                                                "messages": self.recorder.messages}}
