"""Which COMMAND_LONGs a firmware answers, and how (firmware_sim.gcs.ack_result over the assembler's record)."""

from __future__ import annotations

import time

import pytest

from firmware_sim.gcs import ack_result
from onboard.links.errors import LinkDecodeError, Reason
from onboard.links.mavlink_codec import MavlinkDecoder, MavlinkEncoder
from onboard.links.mavlink_dialect import mavlink2 as mav
from onboard.links.mavlink_mapping import GCS_COMPID, GCS_SYSID

from .harness import KEY


def command(target: int, cmd: int, *params: float) -> mav.MAVLink_message:
    p = [*params, *[0.0] * (7 - len(params))]
    return mav.MAVLink_command_long_message(target, 1, cmd, 0, *p)


def acks(*messages: mav.MAVLink_message, age_s: float = 0.0) -> list[int]:
    gcs, fw = MavlinkEncoder(sysid=GCS_SYSID, compid=GCS_COMPID, key=KEY), MavlinkDecoder(key=KEY, local_truck=0)
    for m in messages:
        try:
            fw.decode_packet(gcs.pack(m), time.time() - age_s)
        except LinkDecodeError as err:
            assert err.reason in (Reason.MALFORMED, Reason.STALE)
    seen = fw.assembler.commands
    assert all((c.sysid, c.compid) == (GCS_SYSID, GCS_COMPID) for c in seen)
    return [ack_result(c, c.params[1]) for c in seen]


@pytest.mark.parametrize(("msg", "result"), [
    (command(1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1), mav.MAV_RESULT_ACCEPTED),
    (command(0, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0), mav.MAV_RESULT_ACCEPTED),  # broadcast: every firmware obeys
    (command(1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0.5), mav.MAV_RESULT_DENIED),
    (command(0, mav.MAV_CMD_DO_FLIGHTTERMINATION, 1), mav.MAV_RESULT_ACCEPTED),
    (command(1, mav.MAV_CMD_DO_SET_MODE, 1, 15), mav.MAV_RESULT_ACCEPTED),  # GUIDED
    (command(1, mav.MAV_CMD_DO_SET_MODE, 1, 4), mav.MAV_RESULT_DENIED),  # HOLD: the firmware only drives GUIDED
    (command(1, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1), mav.MAV_RESULT_UNSUPPORTED),
])
def test_every_command_for_this_truck_gets_one_ack(msg: mav.MAVLink_message, result: int) -> None:
    assert acks(msg) == [result]


def test_a_command_for_another_truck_gets_none() -> None:
    assert acks(command(2, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == []


def test_a_command_too_old_to_obey_is_temporarily_rejected() -> None:
    """Older than 10 periods of ArmCommand (1 Hz) since it reached the kernel: not obeyed, and so not accepted."""
    assert acks(command(1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1), age_s=15.0) == [mav.MAV_RESULT_TEMPORARILY_REJECTED]
