"""ROS 2 on this host only, for the monitor, ``coophaul sim --ros`` and the tests (imports nothing of ROS).

``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` keeps discovery on this host, but rmw_fastrtps then still binds two
UDP sockets on 0.0.0.0 and on the host's own address (measured: ``/proc/PID/net/udp`` of a node's sockets).
Unless the environment already chose (a discovery range, a Fast DDS profile, another RMW), :func:`apply`
selects :data:`PROFILE`, a Fast DDS profile whose participants bind only 127.0.0.1 and discover by unicast to
it, and leaves the rmw's own discovery settings alone (``SYSTEM_DEFAULT``). Nodes started with ``LOCALHOST``
(RViz, Foxglove, ``ros2 topic echo``) and nodes under this profile find each other (checked both ways).
"""

from __future__ import annotations

from collections.abc import MutableMapping
from pathlib import Path

PROFILE = Path(__file__).with_name("fastdds_loopback.xml")
CHOICES = ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_LOCALHOST_ONLY", "FASTRTPS_DEFAULT_PROFILES_FILE",
           "FASTDDS_DEFAULT_PROFILES_FILE")


def apply(environ: MutableMapping[str, str]) -> None:
    """Make ``environ`` (``os.environ`` before rclpy is imported) keep ROS 2 on 127.0.0.1, unless it chose."""
    if any(environ.get(k) for k in CHOICES):
        return
    if environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp") != "rmw_fastrtps_cpp":
        environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"  # another middleware: its own localhost mode
        return
    environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(PROFILE)
    environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SYSTEM_DEFAULT"
