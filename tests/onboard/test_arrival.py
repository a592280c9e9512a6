"""The send times a runtime gives a drained batch: a backlog is spread back over the span its streams show."""

from __future__ import annotations

import math

import pytest

from onboard.contract.arrival import after_stall, arrival_times, backlog_span_s, in_send_order
from onboard.contract.messages import EStop, FirmwareStatus, PositionFix, TruckState, period_s
from onboard.estimation.filters import PoseFilter

ST = period_s(FirmwareStatus)


def _status(truck: int = 0, speed: float = 1.0) -> FirmwareStatus:
    return FirmwareStatus(truck, True, False, speed, 0.0, 7.4)


def _fix(x: float, truck: int = 0) -> PositionFix:
    return PositionFix(truck, x, 0.0, 0.02)


def _state(truck: int = 1) -> TruckState:
    return TruckState(truck, 0.0, 0.0, 0.0, 0.0, 0, False, False, 0, 0)


def test_one_message_per_stream_is_stamped_with_the_drain_time() -> None:
    batch = [_status(), _fix(1.0), _state(), EStop(3, True)]
    assert backlog_span_s(batch) == 0.0
    assert arrival_times(batch, 10.0, 9.98) == [10.0] * 4
    assert arrival_times([], 10.0, 9.98) == []


def test_a_backlog_is_spread_in_read_order_over_the_span_of_its_longest_stream() -> None:
    batch = [_status(), _status(), _fix(1.0), _status(), _status()]  # four statuses: three periods
    assert backlog_span_s(batch) == pytest.approx(3 * ST)
    times = arrival_times(batch, 10.0, 9.5)
    assert times == pytest.approx([10.0 - 3 * ST * (4 - i) / 4 for i in range(5)])
    assert times[-1] == 10.0


def test_the_span_stops_at_the_previous_drain() -> None:
    many = [_status() for _ in range(20)]
    assert min(arrival_times(many, 10.0, 9.9)) == pytest.approx(9.9)
    assert arrival_times(many, 10.0, -math.inf)[0] == pytest.approx(10.0 - 19 * ST)  # the first drain
    assert arrival_times(many, 10.0, 10.0) == [10.0] * 20


def test_streams_are_per_sender() -> None:
    assert backlog_span_s([_status(0), _status(1), _state(0), _state(1)]) == 0.0
    assert backlog_span_s([_state(1), _state(2), _state(1)]) == pytest.approx(period_s(TruckState))


def test_links_are_merged_in_time_order_link_order_breaking_ties() -> None:
    fw = [_status(), _fix(1.0), _status()]  # two statuses: one period
    peers = [_state()]
    timed = in_send_order([fw, peers], 1.0, 0.0)
    assert [m for _, _, m in timed] == [fw[0], fw[1], fw[2], peers[0]]
    assert [k for _, k, _ in timed] == [0, 0, 0, 1]
    assert [t for t, _, _ in timed] == pytest.approx([1.0 - ST, 1.0 - ST / 2, 1.0, 1.0])


def _drive(batches_of: str) -> tuple[float, int]:
    """A truck at 3 m/s whose process stood for 150 ms: its along-track error once the backlog is fed, and
    how many fixes the gate rejected."""
    v = 3.0
    pose = PoseFilter()
    pose.reset(0.0, 0.0, 0.0, 0.0, sigma_xy_m=0.02, sigma_heading_rad=0.01)
    for k in range(1, 51):  # a second of steady driving: a status each drain, a fix every fifth
        t = k * ST
        pose.on_firmware(_status(speed=v), t)
        if k % 5 == 0:
            pose.on_fix(_fix(v * t), t)
    t0 = 50 * ST
    backlog: list[FirmwareStatus | PositionFix] = []
    for k in range(1, 8):  # what was sent while it stood, in the order sent
        backlog.append(_status(speed=v))
        if k == 5:
            backlog.append(_fix(v * (t0 + k * ST)))
    now = t0 + 0.15
    pairs = in_send_order([backlog], now, t0) if batches_of == "send times" else [(now, 0, m) for m in backlog]
    for when, _, msg in pairs:
        if isinstance(msg, PositionFix):
            pose.on_fix(msg, when)
        else:
            pose.on_firmware(msg, when)
    pose.predict(now)
    return pose.pose[0] - v * now, pose.rejected_fixes


def test_a_backlogged_fix_is_fused_where_it_belongs_not_as_a_fix_of_now() -> None:
    error, rejected = _drive("send times")
    assert abs(error) < 0.03 and rejected == 0
    # stamped with the read time, the fix is 0.15 m behind where the truck is "now": the gate throws it out
    # (and a run of such rejections would re-initialise the filter onto an old fix)
    assert _drive("read time")[1] == 1


def test_the_steady_state_is_everything_at_now_in_batch_then_read_order() -> None:
    fix, status = PositionFix(0, 1.0, 2.0, 0.03), FirmwareStatus(0, True, False, 0.5, 0.0, 7.4)
    assert in_send_order([[status], [fix]], 10.0, 9.98) == [(10.0, 0, status), (10.0, 1, fix)]
    assert in_send_order([[], []], 10.0, 9.98) == []


def test_a_drain_follows_a_stall_only_after_more_than_two_periods_and_never_the_first() -> None:
    period = 0.02
    assert not after_stall(period, period) and not after_stall(2 * period, period)  # the steady state, a late tick
    assert after_stall(2 * period + 1e-6, period) and after_stall(0.15, period)  # ... a stall of the process
    assert not after_stall(math.inf, period)  # the first drain (no previous one) reads what is queued
