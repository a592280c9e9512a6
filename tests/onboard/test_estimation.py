"""Own-pose EKF and peer tracks: convergence, gating, timeouts, and the specialised update."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.contract.messages import PositionFix, TruckPose, TruckState, stale_after_s
from onboard.estimation.filters import PeerTracker, PoseFilter, PoseFilterConfig, chi2_quantile, wrap_angle

DT = 0.02  # 50 Hz control / odometry
FIX_EVERY = 5  # 10 Hz fixes


def drive(
    pf: PoseFilter,
    rng: np.random.Generator,
    t0: float,
    seconds: float,
    truth: list[float],
    speed: float,
    yaw_rate: float,
    fix_sigma: float = 0.05,
    odometry: bool = True,
    fixes: bool = True,
) -> float:
    """Move ``truth`` = [x, y, heading] as a unicycle and feed the filter; returns the end time."""
    t = t0
    for k in range(round(seconds / DT)):
        t += DT
        hm = truth[2] + 0.5 * yaw_rate * DT
        truth[0] += speed * math.cos(hm) * DT
        truth[1] += speed * math.sin(hm) * DT
        truth[2] = wrap_angle(truth[2] + yaw_rate * DT)
        if odometry:
            pf.on_odometry(speed + rng.normal(0, 0.02), yaw_rate + rng.normal(0, 0.02), t)
        else:
            pf.predict(t)
        if fixes and k % FIX_EVERY == 0:
            pf.on_fix(
                PositionFix(0, truth[0] + rng.normal(0, fix_sigma), truth[1] + rng.normal(0, fix_sigma), fix_sigma), t
            )
    return t


def test_uninitialised_filter_is_not_confident_and_first_fix_places_it() -> None:
    pf = PoseFilter()
    assert not pf.is_confident(10.0)
    assert pf.position_sigma() == math.inf
    pf.predict(1.0)  # no-op, must not raise
    assert pf.on_fix(PositionFix(0, 3.0, -2.0, 0.05), 1.0)
    assert pf.initialized
    assert pf.pose[:2] == (3.0, -2.0)
    assert pf.position_sigma() == pytest.approx(0.05)
    assert pf.is_confident(0.1)


@pytest.mark.parametrize("coast", [False, True])
def test_pose_filter_jacobian_is_the_unicycle_derivative(coast: bool) -> None:
    """The ``F`` the pose filter hands to its covariance step is the derivative of its state step
    (central differences of ``predict_x``), with odometry and coasting."""
    pf = PoseFilter()
    pf.reset(0.0, 1.0, 2.0, 0.3, 0.4, sigma_xy_m=0.2, sigma_heading_rad=0.4)
    if not coast:
        pf.on_odometry(0.45, 0.3, 0.0)
    dt = 0.1 if coast else 0.02  # coasting: braking, not yet stopped
    seen: list[tuple[np.ndarray, object]] = []
    inner = pf.ekf.predict
    pf.ekf.predict = lambda u=0, **kw: (seen.append((pf.ekf.F.copy(), u)), inner(u=u, **kw))  # type: ignore
    x0 = pf.ekf.x.copy()
    pf.predict(dt)
    (F, u), = seen

    def step(x: np.ndarray) -> np.ndarray:
        ekf = PoseFilter().ekf
        ekf.x = x.copy()
        ekf.predict_x(u)
        return ekf.x[:, 0]

    eps = 1e-6
    numeric = np.column_stack([(step(x0 + eps * e) - step(x0 - eps * e)) / (2 * eps) for e in np.eye(4)[:, :, None]])
    np.testing.assert_allclose(F, numeric, atol=1e-8)


def test_peer_estimate_matches_filterpy_get_prediction() -> None:
    rng = np.random.default_rng(3)
    tr = PeerTracker(own_truck=0)
    for k in range(12):
        tr.on_state(state(1, 0.4 * k * 0.1 + rng.normal(0, 0.02), 1.0 + rng.normal(0, 0.02), 0.2, 0.4), k * 0.1)
    kf = tr._peers[1].kf
    for age in (0.0, 0.05, 0.3, 2.0):
        x, p = kf.get_prediction(F=tr._F_of(age), Q=tr._Q_of(age))
        est = tr.estimate(1, 1.1 + age)
        assert est is not None
        assert (est.x_m, est.y_m, est.vx_mps, est.vy_mps) == pytest.approx(tuple(x[:, 0]), rel=1e-12)
        w = np.linalg.eigvalsh(p[:2, :2]).max()
        assert est.position_sigma_m == pytest.approx(math.sqrt(w), rel=1e-9)


def test_converges_on_a_curve_from_a_wrong_heading() -> None:
    rng = np.random.default_rng(2)
    pf = PoseFilter()
    truth = [0.0, 0.0, 0.4]
    pf.reset(0.0, 0.1, -0.1, heading_rad=-0.3, sigma_xy_m=0.2, sigma_heading_rad=1.0)
    drive(pf, rng, 0.0, 8.0, truth, speed=0.5, yaw_rate=0.15)
    x, y, h, v = pf.pose
    assert math.hypot(x - truth[0], y - truth[1]) < 0.06
    assert abs(wrap_angle(h - truth[2])) < 0.1
    assert v == pytest.approx(0.5, abs=0.1)
    assert pf.is_confident(0.05)
    assert pf.rejected_fixes == 0


def test_reverse_driving_keeps_heading() -> None:
    rng = np.random.default_rng(3)
    pf = PoseFilter()
    truth = [0.0, 0.0, 0.0]
    pf.reset(0.0, 0.0, 0.0, heading_rad=0.0, sigma_xy_m=0.05, sigma_heading_rad=0.2)
    drive(pf, rng, 0.0, 6.0, truth, speed=-0.4, yaw_rate=0.0)
    x, _, h, v = pf.pose
    assert x == pytest.approx(truth[0], abs=0.06) and truth[0] < -2.0
    assert abs(wrap_angle(h)) < 0.1  # facing the same way, not flipped by pi
    assert v < 0


def test_outlier_fixes_are_rejected_and_counted() -> None:
    rng = np.random.default_rng(4)
    pf = PoseFilter()
    truth = [0.0, 0.0, 0.0]
    pf.reset(0.0, 0.0, 0.0, sigma_xy_m=0.05, sigma_heading_rad=0.1)
    t = drive(pf, rng, 0.0, 2.0, truth, 0.5, 0.0)
    before = pf.pose
    for k in range(5):
        t += DT
        pf.on_odometry(0.5, 0.0, t)
        truth[0] += 0.5 * DT
        assert not pf.on_fix(PositionFix(0, truth[0] + 3.0, truth[1] - 2.0, 0.05), t)
        assert pf.rejected_fixes == k + 1
    assert pf.last_mahalanobis_sq > chi2_quantile(pf.config.gate_probability, 2)
    assert math.hypot(pf.pose[0] - truth[0], pf.pose[1] - truth[1]) < 0.1  # not dragged off
    assert pf.pose[0] > before[0]
    assert pf.on_fix(PositionFix(0, truth[0], truth[1], 0.05), t)
    assert pf.consecutive_rejections == 0


def test_a_long_run_of_rejections_reinitialises_on_the_fix() -> None:
    """The truck was carried away (or the start was wrong): the fixes are the truth."""
    pf = PoseFilter(PoseFilterConfig(reinit_after_rejections=10))
    pf.reset(0.0, 0.0, 0.0, sigma_xy_m=0.02, sigma_heading_rad=0.1)
    t = 0.0
    for k in range(10):
        t += 0.1
        pf.on_odometry(0.0, 0.0, t)
        used = pf.on_fix(PositionFix(0, 5.0, 5.0, 0.05), t)
        assert used == (k == 9)
    assert pf.reinitialisations == 1
    assert pf.pose[:2] == (5.0, 5.0)
    assert pf.rejected_fixes == 10


def test_covariance_grows_without_fixes_until_not_confident() -> None:
    pf = PoseFilter()
    pf.reset(0.0, 0.0, 0.0, sigma_xy_m=0.02, sigma_heading_rad=0.05, sigma_speed_mps=0.01)
    sigmas = []
    t = 0.0
    for _ in range(20 * 50):  # 20 s standing still, odometry fresh, no fixes
        t += DT
        pf.on_odometry(0.0, 0.0, t)
        sigmas.append(pf.position_sigma())
    assert all(b > a for a, b in itertools.pairwise(sigmas))
    assert pf.is_confident(0.05) is False and sigmas[0] < 0.05
    assert pf.fix_age(t) == math.inf


def test_lost_odometry_coasts_with_growing_noise() -> None:
    rng = np.random.default_rng(5)
    cfg = PoseFilterConfig()

    def run(odometry: bool) -> tuple[PoseFilter, list[float]]:
        pf = PoseFilter(cfg)
        truth = [0.0, 0.0, 0.0]
        pf.reset(0.0, 0.0, 0.0, speed_mps=0.5, sigma_xy_m=0.05, sigma_heading_rad=0.05, sigma_speed_mps=0.05)
        t = drive(pf, rng, 0.0, 1.0, truth, 0.5, 0.0)
        growth = []
        for _ in range(4):
            s0 = pf.position_sigma()
            t = drive(pf, rng, t, 0.5, truth, 0.5, 0.0, odometry=odometry, fixes=False)
            growth.append(pf.position_sigma() - s0)
        return pf, growth

    with_odo, _ = run(True)
    coast, g_coast = run(False)
    assert not coast.odometry_fresh(coast.time) and with_odo.odometry_fresh(with_odo.time)
    assert coast.position_sigma() > 3 * with_odo.position_sigma()
    assert all(b > a for a, b in itertools.pairwise(g_coast))  # growth accelerates
    # a silent firmware's drive brakes: 1 s at 0.5 m/s, the odometry's timeout on the last sample, then braked at
    # 2 m/s² — and the 1.5 m it would have reached, had it driven on at 0.5 m/s, within 2 sigma
    stopped = 0.5 + 0.5 * cfg.odo_timeout_s + 0.5**2 / (2 * cfg.coast_brake_mps2)
    assert coast.pose[0] == pytest.approx(stopped, abs=0.1) and coast.pose[3] == 0.0
    assert abs(1.5 - coast.pose[0]) < 2 * coast.position_sigma()


def test_a_held_odometry_sample_is_doubted_by_the_speed_the_truck_could_have_gained() -> None:
    """Between samples the last wheel speed is held; after lost samples, and for a truck that accelerates hard,
    the speed doubt is the sample's noise plus its mean age over the step times the acceleration."""
    def speed_var(accel: float, step_s: float) -> float:
        pf = PoseFilter(PoseFilterConfig(odo_hold_accel_mps2=accel))
        pf.reset(0.0, 0.0, 0.0, speed_mps=1.0)
        pf.on_odometry(1.0, 0.0, 0.0)
        pf.predict(step_s)
        return float(pf.ekf.P[3, 3])

    noise = PoseFilterConfig().odo_speed_sigma_mps ** 2
    assert speed_var(1.0, DT) == pytest.approx(noise + (1.0 * DT / 2) ** 2)
    assert speed_var(36.0, 3 * DT) == pytest.approx(noise + (36.0 * 3 * DT / 2) ** 2)  # two samples lost, speed-up 6
    assert speed_var(0.0, 3 * DT) == pytest.approx(noise)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.tuples(st.floats(-1.0, 1.0), st.floats(-3.0, 3.0), st.floats(0.001, 0.3), st.booleans()),
        min_size=1,
        max_size=60,
    )
)
def test_covariance_stays_symmetric_positive_definite(steps: list[tuple[float, float, float, bool]]) -> None:
    pf = PoseFilter()
    pf.reset(0.0, 0.0, 0.0, sigma_xy_m=0.1, sigma_heading_rad=0.5)
    t = 0.0
    for v, w, dt, fix in steps:
        t += dt
        pf.on_odometry(v, w, t)
        if fix:
            x, y, _, _ = pf.pose
            pf.on_fix(PositionFix(0, x + 0.03, y - 0.02, 0.05), t)
        p = pf.ekf.P
        np.testing.assert_allclose(p, p.T, atol=1e-12)
        assert np.linalg.eigvalsh(p).min() > 0
        assert -math.pi <= pf.pose[2] < math.pi


# --------------------------------------------------------------------------- peers


def state(truck: int, x: float, y: float, heading: float = 0.0, speed: float = 0.0, cell: int = 0) -> TruckState:
    return TruckState(truck, x, y, heading, speed, cell, False, False, 0, 0)


def test_peer_track_predicts_at_constant_velocity_between_messages() -> None:
    tr = PeerTracker(own_truck=0)
    t = 0.0
    for k in range(20):
        tr.on_state(state(1, 0.5 * t, 1.0, heading=0.0, speed=0.5), t)
        t = (k + 1) * 0.1
    last = tr.estimate(1, 1.9)
    ahead = tr.estimate(1, 2.4)
    assert last is not None and ahead is not None
    assert ahead.x_m == pytest.approx(0.5 * 2.4, abs=0.03)
    assert ahead.y_m == pytest.approx(1.0, abs=0.02)
    assert ahead.vx_mps == pytest.approx(0.5, abs=0.05)
    assert ahead.position_sigma_m > last.position_sigma_m
    assert not ahead.stale and ahead.age_s == pytest.approx(0.5)


def test_silent_peer_grows_uncertain_turns_stale_and_recovers() -> None:
    tr = PeerTracker(own_truck=0)
    for k in range(10):
        tr.on_state(state(2, 1.0, 1.0), k * 0.1)
    limit = stale_after_s(TruckState)
    fresh = tr.estimate(2, 0.9 + limit - 0.01)
    stale = tr.estimate(2, 0.9 + limit + 0.01)
    assert fresh is not None and stale is not None
    assert not fresh.stale and stale.stale
    sigmas = [e.position_sigma_m for e in (tr.estimate(2, 0.9 + d) for d in (0.1, 0.5, 1.0, 2.0)) if e]
    assert sigmas == sorted(sigmas) and sigmas[-1] > 2 * sigmas[0]
    tr.on_state(state(2, 1.0, 1.0), 5.0)
    back = tr.estimate(2, 5.0)
    assert back is not None and not back.stale and back.position_sigma_m < sigmas[-1]


def test_peer_tracker_ignores_itself_and_messages_from_the_past() -> None:
    tr = PeerTracker(own_truck=1)
    tr.on_state(state(1, 9.0, 9.0), 0.0)
    assert tr.known() == ()
    tr.on_state(state(0, 2.0, 0.0), 1.0)
    tr.on_state(state(0, 7.0, 0.0), 0.5)  # arrives after a newer one
    est = tr.estimate(0, 1.0)
    assert est is not None and est.x_m == pytest.approx(2.0)
    assert tr.estimate(3, 1.0) is None
    assert [e.truck for e in tr.estimates(1.0)] == [0]


def test_chi2_quantile_matches_known_values() -> None:
    assert chi2_quantile(0.95, 2) == pytest.approx(5.991465, rel=1e-6)
    assert chi2_quantile(0.999, 2) == pytest.approx(13.815511, rel=1e-6)
    assert chi2_quantile(0.95, 4) == pytest.approx(9.487729, rel=1e-6)
    assert chi2_quantile(0.9999, 4) == pytest.approx(23.512742, rel=1e-6)
    with pytest.raises(ValueError, match="dof"):
        chi2_quantile(0.9, 3)


def test_a_peer_that_jumps_restarts_its_track() -> None:
    """Its own filter re-initialised: blending the jump with our track would put it nowhere."""
    tr = PeerTracker(own_truck=0)
    for k in range(5):
        tr.on_state(state(1, 9.0, 0.0), k * 0.1)
    tr.on_state(state(1, 1.4, 0.0), 0.5)
    est = tr.estimate(1, 0.5)
    assert est is not None and est.x_m == pytest.approx(1.4)
    assert tr.resets == 1
    tr.on_state(state(1, 1.45, 0.0), 0.6)  # ordinary noise is fused, not reset
    assert tr.resets == 1


def test_peer_filter_matches_filterpy_generic_predict_and_update() -> None:
    """A peer's track, message by message, against filterpy's generic KalmanFilter with the same F, Q, H
    and R: state, covariance, Mahalanobis distance and the update's y/S/SI/K."""
    from filterpy.kalman import KalmanFilter

    rng = np.random.default_rng(11)
    tr = PeerTracker(own_truck=0)
    ref = KalmanFilter(dim_x=4, dim_z=4)
    ref.H, ref.R = np.eye(4), tr._R.copy()
    t, truth = 0.0, np.array([1.0, -2.0, 0.3, 0.1])
    for k in range(40):
        dt = float(rng.uniform(0.02, 0.4))
        t += dt
        truth[:2] += truth[2:] * dt
        speed, heading = float(np.hypot(*truth[2:])), float(np.arctan2(truth[3], truth[2]))
        msg = state(1, float(truth[0] + rng.normal(0, 0.05)), float(truth[1] + rng.normal(0, 0.05)), heading,
                    speed + float(rng.normal(0, 0.1)))
        tr.on_state(msg, t)
        z = np.array([[msg.x_m], [msg.y_m], [msg.speed_mps * math.cos(heading)], [msg.speed_mps * math.sin(heading)]])
        if k == 0:
            ref.x, ref.P = z.copy(), ref.R.copy()
            continue
        ref.predict(F=tr._F_of(dt), Q=tr._Q_of(dt))
        ref.update(z)
        kf = tr._peers[1].kf
        np.testing.assert_allclose(kf.x, ref.x, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(kf.P, ref.P, rtol=1e-8, atol=1e-14)
        assert kf.mahalanobis == pytest.approx(ref.mahalanobis, rel=1e-9)
        for name in ("y", "S", "SI", "K"):
            np.testing.assert_allclose(getattr(kf, name), getattr(ref, name), rtol=1e-8, atol=1e-12)
        truth[2:] += rng.normal(0, 0.05, size=2)  # the peer changes its velocity a little
    assert tr.resets == 0


def test_a_broadcast_fused_in_parts_is_the_broadcast_fused_whole() -> None:
    """A TruckPose (position alone) then its whole state (velocity alone) give the track that the whole
    state alone gives: one broadcast is fused once. A pose without its rest moves the track and keeps it
    fresh; a standing truck's identical poses are each fused. A track starts on a whole state."""
    rng = np.random.default_rng(5)
    whole, parts, poses = PeerTracker(own_truck=0), PeerTracker(own_truck=0), PeerTracker(own_truck=0)
    t, x = 0.0, 0.0
    for k in range(30):
        t += 0.1
        x += 0.05
        msg = state(1, x + float(rng.normal(0, 0.03)), 1.0, heading=0.1, speed=0.5 + float(rng.normal(0, 0.05)))
        pose = TruckPose(*(getattr(msg, f) for f in TruckState.__slots__))
        whole.on_state(msg, t)
        parts.on_state(pose, t)  # the first is ignored: a track starts on a whole state
        parts.on_state(msg, t)
        poses.on_state(msg if k == 0 else pose, t)
        np.testing.assert_allclose(parts._peers[1].kf.x, whole._peers[1].kf.x, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(parts._peers[1].kf.P, whole._peers[1].kf.P, rtol=1e-9, atol=1e-15)
    est = poses.estimate(1, t)
    assert est is not None and not est.stale and est.x_m == pytest.approx(x, abs=0.1)
    assert est.vx_mps == pytest.approx(0.5, abs=0.25)  # the velocity from 3 cm-noisy positions alone
    still = PeerTracker(own_truck=0)
    for k in range(10):
        m = state(1, 3.0, 1.0)
        still.on_state(m if k == 0 else TruckPose(*(getattr(m, f) for f in TruckState.__slots__)), 0.1 * k)
    first_sigma = PeerTracker(own_truck=0)
    first_sigma.on_state(state(1, 3.0, 1.0), 0.0)
    e_still, e_first = still.estimate(1, 0.9), first_sigma.estimate(1, 0.0)
    assert e_still is not None and e_first is not None
    assert e_still.position_sigma_m < e_first.position_sigma_m  # nine more position fixes, none skipped
    assert parts.resets == whole.resets == poses.resets == still.resets == 0
