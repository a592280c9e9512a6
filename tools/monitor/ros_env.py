"""ROS 2 on this host only, for the monitor, ``coophaul sim --ros`` and the tests (imports nothing of ROS).

``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` keeps discovery on this host, but rmw_fastrtps then still binds two
UDP sockets on 0.0.0.0 and on the host's own address (measured: ``/proc/PID/net/udp`` of a node's sockets),
with or without a Fast DDS profile beside it. So :func:`apply` selects :data:`PROFILE`, a Fast DDS profile
whose participants bind only 127.0.0.1 and discover by unicast to it, with the rmw's own discovery left alone
(``SYSTEM_DEFAULT``) — where nothing was chosen, and where ``LOCALHOST`` was (as the project's machines ask),
since the profile keeps what ``LOCALHOST`` means and closes the two sockets it leaves open. Another choice (a
Fast DDS profile of the user's, another range, another RMW) is left as it is. Nodes started with ``LOCALHOST``
(RViz, Foxglove, ``ros2 topic echo``) and nodes under this profile find each other (checked both ways).
"""

from __future__ import annotations

from collections.abc import MutableMapping
from pathlib import Path

PROFILE = Path(__file__).with_name("fastdds_loopback.xml")
PROFILE_VARS = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")


def apply(environ: MutableMapping[str, str]) -> None:
    """Make ``environ`` (``os.environ`` before rclpy is imported) keep ROS 2 on 127.0.0.1, unless it chose
    something other than this host."""
    if any(environ.get(k) for k in PROFILE_VARS):
        return  # the user's own DDS configuration
    discovery = environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "")
    localhost_only = environ.get("ROS_LOCALHOST_ONLY", "")
    if discovery not in ("", "LOCALHOST") or (not discovery and localhost_only not in ("", "1")):
        return  # another range (SUBNET, OFF, SYSTEM_DEFAULT): the user's choice
    if environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp") != "rmw_fastrtps_cpp":
        environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"  # another middleware: its own localhost mode
        return
    environ.pop("ROS_LOCALHOST_ONLY", None)  # deprecated; it would put the rmw's own localhost mode back
    environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(PROFILE)
    environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SYSTEM_DEFAULT"
