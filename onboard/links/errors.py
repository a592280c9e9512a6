"""The link layer's small error tree and the reasons a received frame is rejected.

Rejections are not errors to the caller: a link counts them by :class:`Reason`
and goes on. :class:`LinkDecodeError` exists so decoders can say *why* in one
place; it never escapes :meth:`onboard.links.base.Link.recv`.
"""

from __future__ import annotations

from enum import StrEnum

from onboard.errors import CoophaulError


class Reason(StrEnum):
    """Why a received frame (a CAN frame or one MAVLink packet) was dropped."""

    BAD_CRC = "bad_crc"  # CAN E2E CRC-8 or MAVLink CRC-16 does not match
    BAD_SIGNATURE = "bad_signature"  # MAVLink 2 signature does not verify with our key
    COUNTER_JUMP = "counter_jump"  # rolling counter / sequence stepped further than allowed
    REPLAY = "replay"  # counter repeated, or signed timestamp not newer than the last one
    STALE = "stale"  # older than 10x its period (RATES) when it reached us
    UNKNOWN_ID = "unknown_id"  # CAN id or MAVLink message id not in the schema
    UNSIGNED = "unsigned"  # MAVLink packet without a signature while signing is on
    MALFORMED = "malformed"  # wrong length/DLC, truncated, bad framing, out-of-range field
    MAVLINK1 = "mavlink1"  # MAVLink 1 frame while signing is on (v1 cannot be signed)
    INCOMPLETE = "incomplete"  # second half of a two-part message whose first half is missing


class LinkError(CoophaulError):
    """Base of every error the link layer raises."""


class LinkInitError(LinkError):
    """A link could not be opened; the message names the interface, channel, port or key file."""


class LinkEncodeError(LinkError, ValueError):
    """A message cannot be put on this wire; the message names the field, e.g. ``TruckState.x_m``."""


class LinkSendError(LinkError):
    """The transport refused a frame (bus off, buffer full, socket error)."""


class LinkClosedError(LinkError):
    """The link was used after :meth:`close`."""


class LinkDecodeError(LinkError):
    """A received frame was rejected for :attr:`reason` (counted by the link, never raised past it)."""

    def __init__(self, reason: Reason, detail: str = "") -> None:
        super().__init__(f"{reason.value}: {detail}" if detail else reason.value)
        self.reason = reason
