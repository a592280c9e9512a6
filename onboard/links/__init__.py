"""Links: how a truck talks to its own firmware and to its peers, over CAN or MAVLink, behind one boundary.

* :mod:`onboard.links.base` — the :class:`Link` boundary, :class:`Role` routing,
  :class:`LinkStats` (rejects by reason) and :class:`Freshness`.
* :mod:`onboard.links.errors` — ``LinkError`` and friends, and :class:`Reason`.
* CAN: :mod:`~onboard.links.can_schema` (the DBC), :mod:`~onboard.links.can_codec`
  (frames + E2E), :mod:`~onboard.links.can_link` (python-can), and
  :mod:`~onboard.links.slcan_hub` (a software bus across processes).
* MAVLink: :mod:`~onboard.links.mavlink_mapping` (which standard message carries
  what), :mod:`~onboard.links.mavlink_codec` (framing, signing, checks),
  :mod:`~onboard.links.mavlink_link` (UDP port plan), :mod:`~onboard.links.mavlink_keys`.

Backends are a name -> (module, class) table, imported on first use, so a runtime
on CAN never loads pymavlink and one on MAVLink never loads cantools.

Opening links::

    from onboard.links.base import Role
    from onboard.links.can_link import CanLink
    CanLink.open("virtual", "site", truck=0, role=Role.RUNTIME)      # in-process bus
    CanLink.open("slcan", "/tmp/coophaul-can/can0", truck=0)         # a port of the slcan hub:
    #   python -m onboard.links.slcan_hub --ports 3 --link-dir /tmp/coophaul-can
    CanLink.open("socketcan", "can0", truck=0, role=Role.FIRMWARE)   # real CAN

    from onboard.links.mavlink_keys import load_key
    from onboard.links.mavlink_link import MavlinkLink
    key = load_key("fleet.key")                                      # 32 raw bytes or 64 hex digits
    MavlinkLink.firmware(0, key)            # firmware of truck 0, udp 127.0.0.1:14600
    MavlinkLink.runtime(0, key)             # its runtime, talking to 14600
    MavlinkLink.peer(0, [0, 1, 2], key)     # its runtime, peers on 14700+p, ground station 14550
    MavlinkLink.monitor(key)                # a ground station on 14550
"""

from __future__ import annotations

import importlib

from onboard.links.base import Freshness, Link, LinkStats, Role, addressed_to
from onboard.links.errors import (
    LinkClosedError,
    LinkDecodeError,
    LinkEncodeError,
    LinkError,
    LinkInitError,
    LinkSendError,
    Reason,
)

LINKS: dict[str, tuple[str, str]] = {
    "can": ("onboard.links.can_link", "CanLink"),
    "mavlink": ("onboard.links.mavlink_link", "MavlinkLink"),
}


def link_class(name: str) -> type[Link]:
    """The Link class registered as ``name`` ("can" or "mavlink")."""
    try:
        module, cls = LINKS[name]
    except KeyError:
        raise LinkInitError(f"link {name!r}: choose one of {sorted(LINKS)}") from None
    return getattr(importlib.import_module(module), cls)


__all__ = [
    "LINKS",
    "Freshness",
    "Link",
    "LinkClosedError",
    "LinkDecodeError",
    "LinkEncodeError",
    "LinkError",
    "LinkInitError",
    "LinkSendError",
    "LinkStats",
    "Reason",
    "Role",
    "addressed_to",
    "link_class",
]
