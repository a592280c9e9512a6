"""State estimation onboard: the truck's own pose and its peers' tracks.

Own pose — :class:`PoseFilter`, a filterpy ``ExtendedKalmanFilter`` over the
unicycle state ``[x, y, heading, speed]`` (metres, map frame; the reference
point is the rear-axle centre, where the fix antenna sits and the bicycle
model of :mod:`onboard.control.pursuit` turns about). Why an EKF and not a UKF: the
motion model is nonlinear only through the heading, and at the 50 Hz control
rate a step moves the truck a centimetre or so, so the first-order
linearisation error is far below the fix noise; the fix is linear in the state,
so the EKF update *is* the exact Kalman update. A UKF would propagate 2n+1 = 9
sigma points per step, several times the cost, for no gain.

Both filters are filterpy's own (``ExtendedKalmanFilter`` and ``KalmanFilter``), stepped by their
``predict`` and ``update``; this module gives them the models: the unicycle step and its Jacobian and
noise, the constant-velocity step and its noise.

Wheel odometry (signed speed, yaw rate) drives the prediction, sample-and-hold
between samples. When odometry stops for longer than its staleness, the firmware
that sends it is silent, and a dead firmware's drive brakes: the filter coasts
on its heading with the speed braked to a stop at ``coast_brake_mps2``, its speed
variance at least the square of the speed so predicted away (the truck may as well
have driven on) and its process noise growing with the outage, so confidence
decays instead of a dead-reckoned guess being trusted. Position
fixes are gated by their Mahalanobis distance (chi-square, 2 d.o.f.); a long
run of rejections means the estimate, not the fixes, is wrong, so the filter
re-initialises on the fix rather than rejecting the truth forever.

Peers — :class:`PeerTracker`, one small linear filterpy ``KalmanFilter`` per
peer (constant velocity, ``[x, y, vx, vy]``) fed by broadcast
:class:`~onboard.contract.messages.TruckState`; between messages it predicts, so a late
or lost message widens the peer's covariance, and the peer turns stale after
:func:`~onboard.contract.messages.stale_after_s` of ``TruckState``. A
:class:`~onboard.contract.messages.TruckPose` (a state's pose part, handed on before the rest) updates
the position alone, and the whole state that follows it with the same pose updates the velocity alone,
so one broadcast is fused once whether it came whole, in parts, or only in part.

Nothing reads a clock: every method takes ``now`` (seconds, any monotonic base).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from onboard.estimation.filterpy_lazy import defer_filterpy_extras

defer_filterpy_extras()  # before filterpy: keeps scipy.stats and scipy.ndimage (~43 MB) out of the runtime

from filterpy.kalman import ExtendedKalmanFilter, KalmanFilter  # noqa: E402
from filterpy.kalman import update as kalman_update  # noqa: E402

from onboard.contract.messages import FirmwareStatus, PositionFix, TruckPose, TruckState, stale_after_s  # noqa: E402


def wrap_angle(a: float) -> float:
    """``a`` wrapped into ``[-pi, pi)``."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def chi2_quantile(probability: float, dof: int) -> float:
    """Chi-square quantile for an even number of degrees of freedom, by bisection on its
    closed-form survival function ``exp(-x/2) * sum_{i<dof/2} (x/2)^i / i!``: exact, and no
    scipy.stats import on the truck."""
    if dof < 2 or dof % 2:
        raise ValueError(f"dof: must be even and >= 2, got {dof}")
    if dof == 2:
        return -2.0 * math.log(1.0 - probability)

    def sf(x: float) -> float:
        h, term, total = 0.5 * x, 1.0, 1.0
        for i in range(1, dof // 2):
            term *= h / i
            total += term
        return math.exp(-h) * total

    lo, hi = 0.0, 1.0
    while sf(hi) > 1.0 - probability:
        hi *= 2.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if sf(mid) > 1.0 - probability else (lo, mid)
    return 0.5 * (lo + hi)


def _max_sigma_2x2(a: float, b: float, c: float) -> float:
    """Square root of the larger eigenvalue of ``[[a, b], [b, c]]``: the worst-axis 1-sigma."""
    half_tr = 0.5 * (a + c)
    disc = math.sqrt(max(0.25 * (a - c) ** 2 + b * b, 0.0))
    return math.sqrt(max(half_tr + disc, 0.0))


@dataclass(frozen=True)
class PoseFilterConfig:
    """Noise model and timeouts of :class:`PoseFilter` (SI units)."""

    odo_speed_sigma_mps: float = 0.05
    """Wheel-speed noise per odometry sample (slip, encoder quantisation)."""
    odo_yaw_rate_sigma_rps: float = 0.05
    """Yaw-rate noise per odometry sample (gyro noise)."""
    odo_hold_accel_mps2: float = 1.0
    """How fast the speed may change while an odometry sample is held until the next (the truck's acceleration;
    the runtime gives its drive profile's): a held sample's speed is doubted by this times its age, so lost
    samples, and a truck that accelerates hard, widen the covariance instead of leaving the filter sure of a
    speed it no longer has."""
    q_xy_m2ps: float = 0.03**2
    """Position random walk (m²/s) on top of odometry: wheel slip, uneven ground. It is why
    the covariance keeps growing while fixes are missing, even at a standstill."""
    q_heading_rad2ps: float = 0.02**2
    """Heading random walk (rad²/s) on top of the gyro."""
    odo_timeout_s: float = stale_after_s(FirmwareStatus)
    """Odometry older than this is not used; the filter coasts instead."""
    coast_q_speed_m2ps3: float = 0.5**2
    """Speed random walk (m²/s³) while coasting without odometry."""
    coast_q_heading_rad2ps: float = 0.3**2
    """Heading random walk (rad²/s) while coasting without odometry."""
    coast_brake_mps2: float = 2.0
    """While coasting, the speed is predicted to brake to a stop at this rate (the RC truck's brakes; the runtime
    gives its drive profile's)."""
    coast_growth_s: float = 0.5
    """While coasting, process noise is scaled by ``1 + outage / coast_growth_s``."""
    gate_probability: float = 0.999
    """A fix whose squared Mahalanobis distance exceeds the chi-square (2 d.o.f.) quantile
    at this probability is rejected as an outlier."""
    reinit_after_rejections: int = 20
    """This many rejections in a row (2 s at 10 Hz) re-initialise the position on the fix."""
    min_fix_sigma_m: float = 0.005
    """Floor on a fix's reported sigma, so a zero sigma cannot make the filter singular."""
    init_heading_sigma_rad: float = math.pi
    """Heading sigma when a fix initialises the filter without a known heading."""
    init_speed_sigma_mps: float = 0.5
    """Speed sigma at initialisation."""


class _UnicycleEKF(ExtendedKalmanFilter):
    """filterpy's EKF with the unicycle as its state step (:meth:`predict_x`); ``F`` and ``Q`` are set for each
    predict, and the fix observes ``H = [I2 0]``."""

    def predict_x(self, u: Any = 0) -> None:
        """filterpy's state-step hook: ``u = (wheel speed, yaw rate, dt, coast brake rate or None)``."""
        self.x = np.array(unicycle(tuple(self.x[:, 0].tolist()), *u)).reshape(4, 1)


def unicycle(state: tuple[float, ...], v_odo: float, w: float, dt: float,
             coast_brake: float | None) -> tuple[float, ...]:
    """The state step: odometry drives it (speed state := wheel speed), or coasting keeps the heading and brakes
    the speed towards 0 at ``coast_brake`` (m/s²), the position following the mean speed of the step."""
    x0, x1, h, v = state
    if coast_brake is not None:
        v1 = braked(v, coast_brake, dt)
        x0 += 0.5 * (v + v1) * math.cos(h) * dt
        x1 += 0.5 * (v + v1) * math.sin(h) * dt
        v = v1
    else:
        hm = h + 0.5 * w * dt  # midpoint heading: second-order accurate on arcs
        x0 += v_odo * math.cos(hm) * dt
        x1 += v_odo * math.sin(hm) * dt
        h += w * dt
        v = v_odo
    return x0, x1, wrap_angle(h), v


def braked(v: float, brake_mps2: float, dt: float) -> float:
    """Speed ``v`` after braking at ``brake_mps2`` for ``dt`` (never past 0)."""
    return math.copysign(max(abs(v) - brake_mps2 * dt, 0.0), v)


_H_FIX = np.array(((1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0)))


_EYE2, _EYE4 = np.eye(2), np.eye(4)  # read only: copied or scaled where used


def _h_jacobian(_x: np.ndarray) -> np.ndarray:
    return _H_FIX


def _h_fix(x: np.ndarray) -> np.ndarray:
    return x[:2]


class PoseFilter:
    """The truck's own pose estimate: predict from odometry, update from gated fixes.

    Call :meth:`on_odometry` (or :meth:`on_firmware`) as odometry arrives, :meth:`on_fix`
    as fixes arrive and :meth:`predict` at each control tick; all take ``now``.
    The filter is not :attr:`initialized` (and never confident) until a first fix or
    :meth:`reset` places it.
    """

    def __init__(self, config: PoseFilterConfig | None = None) -> None:
        self.config = config or PoseFilterConfig()
        self._gate = chi2_quantile(self.config.gate_probability, 2)
        self.ekf = _UnicycleEKF(dim_x=4, dim_z=2)
        self.initialized = False
        self.accepted_fixes = 0
        self.rejected_fixes = 0
        self.consecutive_rejections = 0
        self.reinitialisations = 0
        self.last_mahalanobis_sq = 0.0
        self.dead_reckoned_m = 0.0  # distance driven (odometry) since the last accepted fix
        self._t = 0.0  # time of the current estimate
        self._t_fix = -math.inf  # time of the last accepted fix
        self._t_odo = -math.inf
        self._t_reset = 0.0  # outage of odometry that never came is counted from here
        self._odo_speed = 0.0
        self._odo_yaw_rate = 0.0
        self._coast_from: float | None = None  # the speed when the current coast began

    # ------------------------------------------------------------------ state

    def reset(
        self,
        now: float,
        x_m: float,
        y_m: float,
        heading_rad: float = 0.0,
        speed_mps: float = 0.0,
        sigma_xy_m: float = 0.1,
        sigma_heading_rad: float | None = None,
        sigma_speed_mps: float | None = None,
    ) -> None:
        """Place the filter (e.g. at a known start pose); counts as no fix."""
        c = self.config
        sh = c.init_heading_sigma_rad if sigma_heading_rad is None else sigma_heading_rad
        sv = c.init_speed_sigma_mps if sigma_speed_mps is None else sigma_speed_mps
        self.ekf.x = np.array((x_m, y_m, wrap_angle(heading_rad), speed_mps)).reshape(4, 1)
        self.ekf.P = np.diag((sigma_xy_m**2, sigma_xy_m**2, sh**2, sv**2))
        self._state = (x_m, y_m, wrap_angle(heading_rad), speed_mps)
        self._t = now
        self._t_reset = now
        self._coast_from = None
        self.consecutive_rejections = 0
        self.initialized = True

    @property
    def pose(self) -> tuple[float, float, float, float]:
        """``(x_m, y_m, heading_rad, speed_mps)`` at the last predict/update."""
        return self._state

    @property
    def time(self) -> float:
        """The time the estimate refers to."""
        return self._t

    def position_sigma(self) -> float:
        """Worst-axis 1-sigma of the position (m); ``inf`` before initialisation."""
        if not self.initialized:
            return math.inf
        p = self.ekf.P
        return _max_sigma_2x2(float(p[0, 0]), float(p[0, 1]), float(p[1, 1]))

    def is_confident(self, max_sigma_m: float) -> bool:
        """Whether the position is known to within ``max_sigma_m`` (1-sigma, worst axis)."""
        return self.position_sigma() <= max_sigma_m

    def fix_age(self, now: float) -> float:
        """Seconds since the last accepted fix (``inf`` if none)."""
        return now - self._t_fix

    def odometry_fresh(self, now: float) -> bool:
        return now - self._t_odo <= self.config.odo_timeout_s

    # ---------------------------------------------------------------- inputs

    def on_firmware(self, status: FirmwareStatus, now: float) -> None:
        self.on_odometry(status.wheel_speed_mps, status.yaw_rate_rps, now)

    def on_odometry(self, speed_mps: float, yaw_rate_rps: float, now: float) -> None:
        """A new odometry sample: integrate the previous one up to ``now``, then hold this one."""
        self.predict(now)
        self._odo_speed = speed_mps
        self._odo_yaw_rate = yaw_rate_rps
        self._t_odo = now

    def predict(self, now: float) -> None:
        """Propagate the estimate to ``now`` (no-op if ``now`` is not later)."""
        dt = now - self._t
        if dt <= 0.0 or not self.initialized:
            if not self.initialized:
                self._t = max(self._t, now)
            return
        c = self.config
        _, _, h, v = self._state
        coast = now - self._t_odo > c.odo_timeout_s
        if coast:
            # Constant velocity and heading, noise growing with the outage.
            outage = now - max(self._t_odo, self._t_reset) - c.odo_timeout_s
            g = 1.0 + max(outage, 0.0) / c.coast_growth_s
            ch, sh = math.cos(h), math.sin(h)
            vm = 0.5 * (v + braked(v, c.coast_brake_mps2, dt))  # the step's mean speed
            # F[0,2], F[0,3], F[1,2], F[1,3], F[3,3]: the step's derivative while it brakes; once it has stopped, the
            # covariance goes on as if it drove on (a speed error moves the position), the other way it may have gone
            f = (-vm * sh * dt, ch * dt, vm * ch * dt, sh * dt, 1.0)
            qxy = g * c.q_xy_m2ps * dt
            q = np.diag((qxy, qxy, g * c.coast_q_heading_rad2ps * dt, g * c.coast_q_speed_m2ps3 * dt))
        else:
            # Odometry as the control input: x' = f(x, u), speed state := wheel speed (F[3,3] = 0).
            v, w = self._odo_speed, self._odo_yaw_rate
            hm = h + 0.5 * w * dt
            ch, sh = math.cos(hm), math.sin(hm)
            f = (-v * sh * dt, 0.0, v * ch * dt, 0.0, 0.0)
            # Q = G M G^T + random walk, G = d f / d(v, w), M = diag(odometry variances).
            held = 0.5 * (self._t + now) - self._t_odo  # the sample's mean age over the step
            sv2 = c.odo_speed_sigma_mps**2 + (c.odo_hold_accel_mps2 * max(held, 0.0)) ** 2
            sw2 = c.odo_yaw_rate_sigma_rps**2
            gvx, gvy = ch * dt, sh * dt
            gwx, gwy, gwh = -0.5 * v * sh * dt * dt, 0.5 * v * ch * dt * dt, dt
            gm = np.array(((gvx, gwx), (gvy, gwy), (0.0, gwh), (1.0, 0.0)))
            q = gm @ np.diag((sv2, sw2)) @ gm.T + np.diag((c.q_xy_m2ps * dt, c.q_xy_m2ps * dt, c.q_heading_rad2ps * dt,
                                                            0.0))
        ekf = self.ekf
        F = ekf.F
        F[:] = _EYE4
        F[0, 2], F[0, 3], F[1, 2], F[1, 3], F[3, 3] = f
        ekf.Q = q
        ekf.predict(u=(self._odo_speed, self._odo_yaw_rate, dt, c.coast_brake_mps2 if coast else None))
        if coast:  # it may as well have driven on: the speed braked away stays in the speed's doubt
            if self._coast_from is None:
                self._coast_from = v
            lost = self._coast_from - float(ekf.x[3, 0])
            ekf.P[3, 3] = max(float(ekf.P[3, 3]), lost * lost)
        else:
            self._coast_from = None
        self._state = tuple(ekf.x[:, 0].tolist())
        self.dead_reckoned_m += abs(v) * dt
        self._t = now

    def on_fix(self, fix: PositionFix, now: float) -> bool:
        """Predict to ``now`` and fuse ``fix`` unless the gate rejects it; returns whether it was used."""
        c = self.config
        sigma = max(fix.sigma_m, c.min_fix_sigma_m)
        if not self.initialized:
            self.reset(now, fix.x_m, fix.y_m, sigma_xy_m=sigma)
            self._accept(now)
            return True
        self.predict(now)
        ekf = self.ekf
        x, p = self._state, ekf.P
        r = sigma * sigma
        # Innovation and its covariance S = H P H^T + R, in closed form for 2x2, to gate the fix before it is fused.
        dx, dy = fix.x_m - x[0], fix.y_m - x[1]
        a, b, d = float(p[0, 0]) + r, float(p[0, 1]), float(p[1, 1]) + r
        det = a * d - b * b
        m2 = (d * dx * dx - 2.0 * b * dx * dy + a * dy * dy) / det
        self.last_mahalanobis_sq = m2
        if m2 > self._gate:
            self.rejected_fixes += 1
            self.consecutive_rejections += 1
            if self.consecutive_rejections >= c.reinit_after_rejections:
                self._reinitialise(fix, sigma, now)
                return True
            return False
        ekf.update(np.array(((fix.x_m,), (fix.y_m,))), _h_jacobian, _h_fix, R=_EYE2 * r)
        ekf.x[2, 0] = wrap_angle(float(ekf.x[2, 0]))
        ekf.P = 0.5 * (ekf.P + ekf.P.T)
        self._state = tuple(ekf.x[:, 0].tolist())
        self._accept(now)
        return True

    def _accept(self, now: float) -> None:
        self.dead_reckoned_m = 0.0
        self.accepted_fixes += 1
        self.consecutive_rejections = 0
        self._t_fix = now

    def _reinitialise(self, fix: PositionFix, sigma: float, now: float) -> None:
        """The estimate has lost the truck (kidnap, bad start): jump to the fix, keep heading but doubt it."""
        _, _, h, v = self.pose
        self.reset(now, fix.x_m, fix.y_m, h, v, sigma_xy_m=sigma)
        self.reinitialisations += 1
        self._accept(now)


# --------------------------------------------------------------------------- peers


@dataclass(frozen=True)
class PeerTrackerConfig:
    """Noise model of :class:`PeerTracker`."""

    position_sigma_m: float = 0.05
    """Noise on a peer's broadcast position (its own filter's error, which it does not send)."""
    speed_sigma_mps: float = 0.1
    """Noise on the velocity reconstructed from its broadcast heading and speed."""
    accel_sigma_mps2: float = 0.5
    """White-acceleration density of the constant-velocity model: how fast a silent peer's
    covariance grows."""
    stale_after_s: float = stale_after_s(TruckState)
    """A peer not heard from for longer than this is stale."""
    reset_probability: float = 0.9999
    """A message this improbable under the track (chi-square, 4 d.o.f.) restarts the track on
    it: the peer's own filter re-initialised, and its word beats our extrapolation."""


@dataclass(slots=True)
class PeerEstimate:
    """A peer's state predicted to the time asked for."""

    truck: int
    x_m: float
    y_m: float
    vx_mps: float
    vy_mps: float
    position_sigma_m: float  # worst-axis 1-sigma
    age_s: float  # since its last message
    stale: bool
    state: TruckState  # its last message (cell, action, load: what it said, not predicted)


class _Peer:
    __slots__ = ("kf", "part", "state", "t")

    def __init__(self, kf: KalmanFilter, state: TruckState, t: float) -> None:
        self.kf = kf
        self.state = state
        self.t = t
        self.part: tuple[float, float, float] | None = None  # the pose of a TruckPose whose rest has not come


# Which parts of the track's measurement ``[x, y, vx, vy]`` a message carries.
_ALL, _POSITION, _VELOCITY = (0, 1, 2, 3), (0, 1), (2, 3)


class PeerTracker:
    """Constant-velocity tracks of every peer, from their ``TruckState`` broadcasts."""

    def __init__(self, own_truck: int, config: PeerTrackerConfig | None = None) -> None:
        self.own_truck = own_truck
        self.config = config or PeerTrackerConfig()
        c = self.config
        self._R = np.diag((c.position_sigma_m**2,) * 2 + (c.speed_sigma_mps**2,) * 2)
        self._peers: dict[int, _Peer] = {}
        self._reset_gate = {4: chi2_quantile(c.reset_probability, 4), 2: chi2_quantile(c.reset_probability, 2)}
        self._parts = {rows: (np.eye(4)[list(rows)], self._R[np.ix_(rows, rows)]) for rows in (_POSITION, _VELOCITY)}
        self.messages = 0
        self.resets = 0

    def known(self) -> tuple[int, ...]:
        return tuple(sorted(self._peers))

    def _F_of(self, dt: float) -> np.ndarray:
        """The constant-velocity state step over ``dt`` seconds."""
        F = _EYE4.copy()
        F[0, 2] = F[1, 3] = dt
        return F

    def _Q_of(self, dt: float) -> np.ndarray:
        """The white-acceleration process noise over ``dt`` seconds."""
        Q = np.zeros((4, 4))
        q = self.config.accel_sigma_mps2**2
        Q[0, 0] = Q[1, 1] = q * dt**3 / 3.0
        Q[0, 2] = Q[2, 0] = Q[1, 3] = Q[3, 1] = q * dt * dt / 2.0
        Q[2, 2] = Q[3, 3] = q * dt
        return Q

    def _start(self, kf: KalmanFilter, z: np.ndarray, rows: tuple[int, ...] = _ALL) -> None:
        """Place the track on one broadcast (its ``rows`` of it), with its noise as covariance."""
        x = kf.x.copy()
        x[list(rows)] = z[list(rows)]
        kf.x = x
        kf.P = self._R.copy()

    def _fuse(self, kf: KalmanFilter, z: np.ndarray, rows: tuple[int, ...]) -> float:
        """Kalman update on the ``rows`` of ``z``; returns the squared Mahalanobis distance of the innovation."""
        if rows == _ALL:
            kf.update(z)
            return float(kf.mahalanobis**2)
        H, R = self._parts[rows]
        zz = z[list(rows)]
        y = zz - H @ kf.x  # the distance by hand: update(return_all=True) would import scipy.stats for its likelihood
        S = H @ kf.P @ H.T + R
        d2 = float((y.T @ np.linalg.solve(S, y))[0, 0])
        kf.x, kf.P = kalman_update(kf.x, kf.P, zz, R, H)
        return d2

    def on_state(self, msg: TruckState, now: float) -> None:
        """Fuse one broadcast (its own and ``now`` < last message time are ignored)."""
        if msg.truck == self.own_truck:
            return
        v, h = msg.speed_mps, msg.heading_rad
        z = (msg.x_m, msg.y_m, v * math.cos(h), v * math.sin(h))
        peer = self._peers.get(msg.truck)
        zc = np.array(z).reshape(4, 1)
        pose = (msg.x_m, msg.y_m, msg.heading_rad)
        part = type(msg) is TruckPose
        if peer is None:
            if part:
                return  # a track starts on a whole state, velocity included
            kf = KalmanFilter(dim_x=4, dim_z=4)
            kf.H = np.eye(4)
            kf.R = self._R.copy()
            self._start(kf, zc)
            self._peers[msg.truck] = _Peer(kf, msg, now)
            self.messages += 1
            return
        dt = now - peer.t
        if dt < 0.0:
            return  # older than what we have: no timestamp to place it by
        rows = _POSITION if part else _VELOCITY if peer.part == pose else _ALL
        kf = peer.kf
        if dt > 0.0:
            kf.predict(F=self._F_of(dt), Q=self._Q_of(dt))
        if self._fuse(kf, zc, rows) > self._reset_gate[len(rows)]:
            self._start(kf, zc, rows)
            self.resets += 1
        peer.part = pose if part else None
        peer.state = msg
        peer.t = now
        self.messages += 1

    def estimate(self, truck: int, now: float) -> PeerEstimate | None:
        """Peer ``truck`` predicted to ``now``; ``None`` if never heard from."""
        peer = self._peers.get(truck)
        if peer is None:
            return None
        age = now - peer.t
        kf = peer.kf
        x, p = kf.get_prediction(F=self._F_of(age), Q=self._Q_of(age)) if age > 0.0 else (kf.x, kf.P)
        x0, x1, vx, vy = x[:, 0].tolist()
        p00, p01, p11 = float(p[0, 0]), float(p[0, 1]), float(p[1, 1])
        return PeerEstimate(
            truck=truck,
            x_m=x0,
            y_m=x1,
            vx_mps=vx,
            vy_mps=vy,
            position_sigma_m=_max_sigma_2x2(p00, p01, p11),
            age_s=age,
            stale=age > self.config.stale_after_s,
            state=peer.state,
        )

    def estimates(self, now: float) -> list[PeerEstimate]:
        """Every peer heard from so far, by truck id."""
        out = []
        for t in self.known():
            e = self.estimate(t, now)
            assert e is not None
            out.append(e)
        return out
