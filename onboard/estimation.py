"""State estimation onboard: the truck's own pose and its peers' tracks.

Own pose — :class:`PoseFilter`, a filterpy ``ExtendedKalmanFilter`` over the
unicycle state ``[x, y, heading, speed]`` (metres, map frame; the reference
point is the rear-axle centre, where the fix antenna sits and the bicycle
model of :mod:`onboard.control` turns about). Why an EKF and not a UKF: the
motion model is nonlinear only through the heading, and at the 50 Hz control
rate a step moves the truck a centimetre or so, so the first-order
linearisation error is far below the fix noise; the fix is linear in the state,
so the EKF update *is* the exact Kalman update. A UKF would propagate 2n+1 = 9
sigma points per step, several times the cost, for no gain we could measure,
and the whole decision (filter, observation, actor, safety) has a 200 µs budget.

Wheel odometry (signed speed, yaw rate) drives the prediction, sample-and-hold
between samples. When odometry stops for longer than its staleness, the filter
coasts on a constant-velocity model whose process noise grows with the outage,
so confidence decays instead of a dead-reckoned guess being trusted. Position
fixes are gated by their Mahalanobis distance (chi-square, 2 d.o.f.); a long
run of rejections means the estimate, not the fixes, is wrong, so the filter
re-initialises on the fix rather than rejecting the truth forever.

Peers — :class:`PeerTracker`, one small linear filterpy ``KalmanFilter`` per
peer (constant velocity, ``[x, y, vx, vy]``) fed by broadcast
:class:`~onboard.messages.TruckState`; between messages it predicts, so a late
or lost message widens the peer's covariance, and the peer turns stale after
:func:`~onboard.messages.stale_after_s` of ``TruckState``.

Nothing reads a clock: every method takes ``now`` (seconds, any monotonic base).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from onboard.filterpy_lazy import defer_filterpy_extras

defer_filterpy_extras()  # before filterpy: keeps scipy.stats and scipy.ndimage (~43 MB) out of the runtime

from filterpy.kalman import ExtendedKalmanFilter, KalmanFilter  # noqa: E402
from mypy_extensions import mypyc_attr  # noqa: E402

from onboard.messages import FirmwareStatus, PositionFix, TruckState, stale_after_s  # noqa: E402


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


def _floats_property(name: str, shape: tuple[int, int]) -> property:
    """filterpy's array attribute ``name`` kept as a tuple of Python floats (``_f_<name>``); the array
    is built, read-only, when read, and an array assigned to it is taken as floats."""
    key, cache = "_f_" + name, "_a_" + name

    def get(self: Any) -> np.ndarray:
        d = self.__dict__
        arr = d.get(cache)
        if arr is None:
            arr = np.array(d[key], dtype=float).reshape(shape)
            arr.flags.writeable = False
            d[cache] = arr
        return arr

    def put(self: Any, value: Any) -> None:
        arr = np.array(value, dtype=float).reshape(shape)
        arr.flags.writeable = False
        self.__dict__[key], self.__dict__[cache] = tuple(arr.ravel().tolist()), arr

    return property(get, put, doc=f"filterpy's ``{name}``, {shape[0]}x{shape[1]} (read-only: assign a new one)")


@mypyc_attr(native_class=False)  # compiled (setup.py), these stay Python classes, as filterpy's are
class _FloatState:
    """filterpy's ``x`` and ``P`` and their ``_prior``/``_post`` records, held as tuples of Python floats.

    A 4-state filter's step is a few dozen scalar products; written on Python floats it costs less
    than the numpy calls that would read and write its 4x4 arrays. The arrays are built when read
    (read-only, so nothing can change one behind the floats' back); filterpy's own generic methods,
    which assign new arrays, work on them unchanged. :meth:`_put` is how the written-out steps store
    a result.
    """

    x = _floats_property("x", (4, 1))
    P = _floats_property("P", (4, 4))
    x_prior = _floats_property("x_prior", (4, 1))
    P_prior = _floats_property("P_prior", (4, 4))
    x_post = _floats_property("x_post", (4, 1))
    P_post = _floats_property("P_post", (4, 4))

    @property
    def state(self) -> tuple[float, ...]:
        """``x`` as 4 floats."""
        return self.__dict__["_f_x"]

    @property
    def cov(self) -> tuple[float, ...]:
        """``P`` as 16 floats, row-major."""
        return self.__dict__["_f_P"]

    def _put(self, x: tuple[float, ...], p: tuple[float, ...], record: str) -> None:
        """Store a step's ``x`` and ``P``, and as ``x_<record>``/``P_<record>`` ("prior" or "post")."""
        d = self.__dict__
        d["_f_x"] = d["_f_x_" + record] = x
        d["_f_P"] = d["_f_P_" + record] = p
        d["_a_x"] = d["_a_P"] = d["_a_x_" + record] = d["_a_P_" + record] = None


@mypyc_attr(native_class=False)
class _DeferredDiagnostics:
    """filterpy's record of the last update (``y``, ``S``, ``SI``, ``K``), built as arrays only when read.

    A specialised update stores a function that builds them (``_pending``); filterpy's own code, which
    assigns them, still can. The written-out filters below would otherwise spend more on these four
    arrays than on the update itself.
    """

    _pending: Callable[[], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] | None = None

    def _diag(self, name: str) -> np.ndarray:
        d = self.__dict__
        make = d.get("_pending")
        if make is not None:
            d["_y"], d["_S"], d["_SI"], d["_K"] = make()
            d["_pending"] = None
        return d[name]

    def _set_diag(self, name: str, value: np.ndarray) -> None:
        if self.__dict__.get("_pending") is not None:
            self._diag(name)  # the other three keep the last update's values
        self.__dict__[name] = value

    y = property(lambda self: self._diag("_y"), lambda self, v: self._set_diag("_y", v))
    S = property(lambda self: self._diag("_S"), lambda self, v: self._set_diag("_S", v))
    SI = property(lambda self: self._diag("_SI"), lambda self, v: self._set_diag("_SI", v))
    K = property(lambda self: self._diag("_K"), lambda self, v: self._set_diag("_K", v))


@mypyc_attr(native_class=False)
class _UnicycleEKF(_FloatState, _DeferredDiagnostics, ExtendedKalmanFilter):
    """filterpy's EKF, its predict and update written out for this model and this sensor.

    State and covariance live where filterpy keeps them (``x``, ``P``, ``x_prior``/``P_prior``,
    ``x_post``/``P_post``), and ``y``, ``S``, ``SI``, ``K``, ``mahalanobis`` and ``log_likelihood``
    describe the last update as filterpy's would. What is specialised is the arithmetic: the
    Jacobian has five non-trivial entries and the fix observes ``H = [I2 0]`` with ``R = r I2``,
    so both steps are a few dozen scalar products on Python floats — where filterpy's generic
    ``dot(F, P).dot(F.T) + Q`` and Joseph-form update make some twenty numpy calls on 4x4 arrays,
    each of which costs more than the maths. Both are tested equal to filterpy's generic
    ``predict``/``update`` (tests/onboard/test_estimation.py). The arrays are built only when read
    (:class:`_FloatState`, :class:`_DeferredDiagnostics`). Its ``F`` and ``Q`` attributes go unused:
    each step's Jacobian and noise are passed to :meth:`propagate`.
    """

    def propagate(self, v_odo: float, w: float, dt: float, coast: bool,
                  f: tuple[float, float, float, float, float], q: tuple[float, ...]) -> None:
        """One EKF predict: the state by the unicycle (:meth:`predict_x`), the covariance by
        ``F P F^T + Q`` for ``F = I`` but ``F[0,2], F[0,3], F[1,2], F[1,3], F[3,3] = f`` and the
        symmetric ``Q`` given by its upper triangle ``q = (q00, q01, q02, q03, q11, q12, q13, q22,
        q23, q33)``."""
        f02, f03, f12, f13, f33 = f
        p00, p01, p02, p03, _, p11, p12, p13, _, _, p22, p23, _, _, _, p33 = self.cov
        # A = F P (rows 0, 1 and 3 change; P is symmetric, p_ij for i > j read as p_ji)
        a00 = p00 + f02 * p02 + f03 * p03
        a01 = p01 + f02 * p12 + f03 * p13
        a02 = p02 + f02 * p22 + f03 * p23
        a03 = p03 + f02 * p23 + f03 * p33
        a11 = p11 + f12 * p12 + f13 * p13
        a12 = p12 + f12 * p22 + f13 * p23
        a13 = p13 + f12 * p23 + f13 * p33
        # M = A F^T + Q, upper triangle (row 2 of A is P's; row 3 is f33 P's)
        q00, q01, q02, q03, q11, q12, q13, q22, q23, q33 = q
        m00 = a00 + f02 * a02 + f03 * a03 + q00
        m01 = a01 + f12 * a02 + f13 * a03 + q01
        m02 = a02 + q02
        m03 = f33 * a03 + q03
        m11 = a11 + f12 * a12 + f13 * a13 + q11
        m12 = a12 + q12
        m13 = f33 * a13 + q13
        m22 = p22 + q22
        m23 = f33 * p23 + q23
        m33 = f33 * f33 * p33 + q33
        self._put(self.unicycle(self.state, v_odo, w, dt, coast),
                  (m00, m01, m02, m03, m01, m11, m12, m13, m02, m12, m22, m23, m03, m13, m23, m33), "prior")

    def update_position(self, zx: float, zy: float, r: float) -> None:
        """filterpy's ``update`` for ``H = [I2 0]``, ``R = r I2``: ``K = P H^T S^-1``, ``x += K y``,
        ``P -= K S K^T`` (equal to the Joseph form for this, the optimal, gain; kept symmetric), and the
        heading wrapped."""
        p00, p01, p02, p03, _, p11, p12, p13, _, _, p22, p23, _, _, _, p33 = self.cov
        a, b, d = p00 + r, p01, p11 + r
        inv = 1.0 / (a * d - b * b)
        x0, x1, x2, x3 = self.state
        y0, y1 = zx - x0, zy - x1
        # K = P[:, :2] S^-1, row by row
        k00, k01 = (p00 * d - p01 * b) * inv, (p01 * a - p00 * b) * inv
        k10, k11 = (p01 * d - p11 * b) * inv, (p11 * a - p01 * b) * inv
        k20, k21 = (p02 * d - p12 * b) * inv, (p12 * a - p02 * b) * inv
        k30, k31 = (p03 * d - p13 * b) * inv, (p13 * a - p03 * b) * inv
        # P - K (H P): H P is P's first two rows
        m00, m01 = p00 - k00 * p00 - k01 * p01, p01 - k00 * p01 - k01 * p11
        m02, m03 = p02 - k00 * p02 - k01 * p12, p03 - k00 * p03 - k01 * p13
        m11, m12, m13 = p11 - k10 * p01 - k11 * p11, p12 - k10 * p02 - k11 * p12, p13 - k10 * p03 - k11 * p13
        m22, m23 = p22 - k20 * p02 - k21 * p12, p23 - k20 * p03 - k21 * p13
        m33 = p33 - k30 * p03 - k31 * p13
        self._put((x0 + k00 * y0 + k01 * y1, x1 + k10 * y0 + k11 * y1,
                   wrap_angle(x2 + k20 * y0 + k21 * y1), x3 + k30 * y0 + k31 * y1),
                  (m00, m01, m02, m03, m01, m11, m12, m13, m02, m12, m22, m23, m03, m13, m23, m33), "post")
        self._pending = lambda: (np.array(((y0,), (y1,))), np.array(((a, b), (b, d))),
                                 np.array(((d * inv, -b * inv), (-b * inv, a * inv))),
                                 np.array((k00, k01, k10, k11, k20, k21, k30, k31)).reshape(4, 2))
        self._log_likelihood = None
        self._likelihood = None
        self._mahalanobis = None

    @staticmethod
    def unicycle(state: tuple[float, ...], v_odo: float, w: float, dt: float, coast: bool) -> tuple[float, ...]:
        """The state step: odometry drives it (speed state := wheel speed), or coasting keeps speed and
        heading."""
        x0, x1, h, v = state
        if coast:
            x0 += v * math.cos(h) * dt
            x1 += v * math.sin(h) * dt
        else:
            hm = h + 0.5 * w * dt  # midpoint heading: second-order accurate on arcs
            x0 += v_odo * math.cos(hm) * dt
            x1 += v_odo * math.sin(hm) * dt
            h += w * dt
            v = v_odo
        return x0, x1, wrap_angle(h), v

    def predict_x(self, u: Any = 0) -> None:
        """filterpy's state-step hook: ``u = (wheel speed, yaw rate, dt, coast)``."""
        self.x = np.array(self.unicycle(self.state, *u)).reshape(4, 1)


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
        self._t = now
        self._t_reset = now
        self.consecutive_rejections = 0
        self.initialized = True

    @property
    def pose(self) -> tuple[float, float, float, float]:
        """``(x_m, y_m, heading_rad, speed_mps)`` at the last predict/update."""
        x, y, h, v = self.ekf.state
        return x, y, h, v

    @property
    def time(self) -> float:
        """The time the estimate refers to."""
        return self._t

    def position_sigma(self) -> float:
        """Worst-axis 1-sigma of the position (m); ``inf`` before initialisation."""
        if not self.initialized:
            return math.inf
        p = self.ekf.cov
        return _max_sigma_2x2(p[0], p[1], p[5])

    def heading_sigma(self) -> float:
        return math.sqrt(self.ekf.cov[10]) if self.initialized else math.inf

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
        _, _, h, v = self.ekf.state
        coast = now - self._t_odo > c.odo_timeout_s
        if coast:
            # Constant velocity and heading, noise growing with the outage.
            outage = now - max(self._t_odo, self._t_reset) - c.odo_timeout_s
            g = 1.0 + max(outage, 0.0) / c.coast_growth_s
            ch, sh = math.cos(h), math.sin(h)
            f = (-v * sh * dt, ch * dt, v * ch * dt, sh * dt, 1.0)  # F[0,2], F[0,3], F[1,2], F[1,3], F[3,3]
            qxy = g * c.q_xy_m2ps * dt
            q = (qxy, 0.0, 0.0, 0.0, qxy, 0.0, 0.0, g * c.coast_q_heading_rad2ps * dt, 0.0,
                 g * c.coast_q_speed_m2ps3 * dt)
        else:
            # Odometry as the control input: x' = f(x, u), speed state := wheel speed (F[3,3] = 0).
            v, w = self._odo_speed, self._odo_yaw_rate
            hm = h + 0.5 * w * dt
            ch, sh = math.cos(hm), math.sin(hm)
            f = (-v * sh * dt, 0.0, v * ch * dt, 0.0, 0.0)
            # Q = G M G^T + random walk, G = d f / d(v, w), M = diag(odometry variances).
            sv2 = c.odo_speed_sigma_mps**2
            sw2 = c.odo_yaw_rate_sigma_rps**2
            gvx, gvy = ch * dt, sh * dt
            gwx, gwy, gwh = -0.5 * v * sh * dt * dt, 0.5 * v * ch * dt * dt, dt
            q = (sv2 * gvx * gvx + sw2 * gwx * gwx + c.q_xy_m2ps * dt,  # q00
                 sv2 * gvx * gvy + sw2 * gwx * gwy,  # q01
                 sw2 * gwx * gwh,  # q02
                 sv2 * gvx,  # q03
                 sv2 * gvy * gvy + sw2 * gwy * gwy + c.q_xy_m2ps * dt,  # q11
                 sw2 * gwy * gwh,  # q12
                 sv2 * gvy,  # q13
                 sw2 * gwh * gwh + c.q_heading_rad2ps * dt,  # q22
                 0.0,  # q23
                 sv2)  # q33
        self.ekf.propagate(self._odo_speed, self._odo_yaw_rate, dt, coast, f, q)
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
        x, p = self.ekf.state, self.ekf.cov
        r = sigma * sigma
        # Innovation and its covariance S = H P H^T + R, in closed form for 2x2.
        dx, dy = fix.x_m - x[0], fix.y_m - x[1]
        a, b, d = p[0] + r, p[1], p[5] + r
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
        self.ekf.update_position(fix.x_m, fix.y_m, r)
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


@dataclass(slots=True, init=False)  # not frozen, its __init__ written out: built every tick (onboard.messages)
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

    def __init__(self, truck: int, x_m: float, y_m: float, vx_mps: float, vy_mps: float, position_sigma_m: float,
                 age_s: float, stale: bool, state: TruckState) -> None:
        self.truck = truck
        self.x_m = x_m
        self.y_m = y_m
        self.vx_mps = vx_mps
        self.vy_mps = vy_mps
        self.position_sigma_m = position_sigma_m
        self.age_s = age_s
        self.stale = stale
        self.state = state


@mypyc_attr(native_class=False)
class _ConstantVelocityKF(_FloatState, _DeferredDiagnostics, KalmanFilter):
    """filterpy's KalmanFilter over a peer's ``[x, y, vx, vy]`` (constant velocity, white acceleration),
    its broadcast observed whole (``H = I4``, ``R = diag(r_pos, r_pos, r_vel, r_vel)``), with predict and
    update written out. ``F``, ``Q``, ``H`` and ``R`` each act on one axis at a time and a track starts
    (and restarts) at ``P = R``, so ``P`` never correlates the x axis with the y axis: each step is two
    2x2 problems in closed form, where filterpy's generic update inverts a 4x4 ``S`` among some thirty
    numpy calls. Tested equal to filterpy's ``predict``/``update`` (tests/onboard/test_estimation.py).
    """

    def start(self, z: tuple[float, float, float, float], r_pos: float, r_vel: float) -> None:
        """Place the track on one broadcast ``z = (x, y, vx, vy)``, with its noise as covariance."""
        self._put(tuple(z), (r_pos, 0.0, 0.0, 0.0, 0.0, r_pos, 0.0, 0.0, 0.0, 0.0, r_vel, 0.0, 0.0, 0.0, 0.0, r_vel),
                  "post")

    def predict_cv(self, dt: float, q: float) -> None:
        """``x = F x``, ``P = F P F^T + Q`` for ``dt`` seconds at white-acceleration density ``q``."""
        x0, x1, vx, vy = self.state
        p = self.cov
        qpp, qpv, qvv = q * dt**3 / 3.0, q * dt * dt / 2.0, q * dt
        out = []
        for i, j in ((0, 2), (1, 3)):  # (position, velocity) of each axis
            a, b, c = p[5 * i], p[4 * i + j], p[5 * j]
            out.append((a + dt * (2.0 * b + dt * c) + qpp, b + dt * c + qpv, c + qvv))
        (ax, bx, cx), (ay, by, cy) = out
        self._put((x0 + dt * vx, x1 + dt * vy, vx, vy),
                  (ax, 0.0, bx, 0.0, 0.0, ay, 0.0, by, bx, 0.0, cx, 0.0, 0.0, by, 0.0, cy), "prior")

    def update_broadcast(self, z: tuple[float, float, float, float], r_pos: float, r_vel: float) -> float:
        """Fuse one broadcast; returns the squared Mahalanobis distance of its innovation."""
        xs = self.state
        p = self.cov
        new_x, blocks, gains, m2 = [0.0] * 4, [], [], 0.0
        for i, j in ((0, 2), (1, 3)):
            a, b, c = p[5 * i], p[4 * i + j], p[5 * j]
            sa, sc = a + r_pos, c + r_vel  # S = P + R on this axis: [[sa, b], [b, sc]]
            inv = 1.0 / (sa * sc - b * b)
            k00, k01 = (a * sc - b * b) * inv, b * r_pos * inv  # K = P S^-1
            k10, k11 = b * r_vel * inv, (c * sa - b * b) * inv
            yp, yv = z[i] - xs[i], z[j] - xs[j]
            new_x[i], new_x[j] = xs[i] + k00 * yp + k01 * yv, xs[j] + k10 * yp + k11 * yv
            m2 += (sc * yp * yp - 2.0 * b * yp * yv + sa * yv * yv) * inv
            # P - K S K^T = (I - K) P, kept symmetric
            blocks.append((a - k00 * a - k01 * b, b - k00 * b - k01 * c, c - k10 * b - k11 * c))
            gains.append((yp, yv, sa, b, sc, inv, k00, k01, k10, k11))
        (ax, bx, cx), (ay, by, cy) = blocks
        self._put(tuple(new_x), (ax, 0.0, bx, 0.0, 0.0, ay, 0.0, by, bx, 0.0, cx, 0.0, 0.0, by, 0.0, cy), "post")
        self._pending = lambda: _cv_diagnostics(gains)
        self._mahalanobis = math.sqrt(m2)
        self._log_likelihood = None
        self._likelihood = None
        return m2


def _cv_diagnostics(gains: Sequence[tuple[float, ...]]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``y``, ``S``, ``SI``, ``K`` of a :class:`_ConstantVelocityKF` update from its two axes' numbers."""
    y, S, SI, K = np.zeros((4, 1)), np.zeros((4, 4)), np.zeros((4, 4)), np.zeros((4, 4))
    for (i, j), (yp, yv, sa, b, sc, inv, k00, k01, k10, k11) in zip(((0, 2), (1, 3)), gains, strict=True):
        y[i, 0], y[j, 0] = yp, yv
        S[i, i], S[i, j], S[j, i], S[j, j] = sa, b, b, sc
        SI[i, i], SI[i, j], SI[j, i], SI[j, j] = sc * inv, -b * inv, -b * inv, sa * inv
        K[i, i], K[i, j], K[j, i], K[j, j] = k00, k01, k10, k11
    return y, S, SI, K


class _Peer:
    __slots__ = ("kf", "state", "t")

    def __init__(self, kf: _ConstantVelocityKF, state: TruckState, t: float) -> None:
        self.kf = kf
        self.state = state
        self.t = t


class PeerTracker:
    """Constant-velocity tracks of every peer, from their ``TruckState`` broadcasts."""

    def __init__(self, own_truck: int, config: PeerTrackerConfig | None = None) -> None:
        self.own_truck = own_truck
        self.config = config or PeerTrackerConfig()
        c = self.config
        self._R = np.diag((c.position_sigma_m**2,) * 2 + (c.speed_sigma_mps**2,) * 2)
        self._F = np.eye(4)
        self._Q = np.zeros((4, 4))
        self._peers: dict[int, _Peer] = {}
        self._reset_gate = chi2_quantile(c.reset_probability, 4)
        self.messages = 0
        self.resets = 0

    def known(self) -> tuple[int, ...]:
        return tuple(sorted(self._peers))

    def _fill(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """``F`` and ``Q`` of ``dt`` seconds as arrays, for filterpy's own generic calls (the tests' reference)."""
        F, Q = self._F, self._Q
        F[0, 2] = F[1, 3] = dt
        q = self.config.accel_sigma_mps2**2
        Q[0, 0] = Q[1, 1] = q * dt**3 / 3.0
        Q[0, 2] = Q[2, 0] = Q[1, 3] = Q[3, 1] = q * dt * dt / 2.0
        Q[2, 2] = Q[3, 3] = q * dt
        return F, Q

    def on_state(self, msg: TruckState, now: float) -> None:
        """Fuse one broadcast (its own and ``now`` < last message time are ignored)."""
        if msg.truck == self.own_truck:
            return
        v, h = msg.speed_mps, msg.heading_rad
        z = (msg.x_m, msg.y_m, v * math.cos(h), v * math.sin(h))
        c = self.config
        r_pos, r_vel = c.position_sigma_m**2, c.speed_sigma_mps**2
        peer = self._peers.get(msg.truck)
        if peer is None:
            kf = _ConstantVelocityKF(dim_x=4, dim_z=4)
            kf.H = np.eye(4)
            kf.R = self._R.copy()
            kf.start(z, r_pos, r_vel)
            self._peers[msg.truck] = _Peer(kf, msg, now)
            self.messages += 1
            return
        dt = now - peer.t
        if dt < 0.0:
            return  # older than what we have: no timestamp to place it by
        kf = peer.kf
        if dt > 0.0:
            kf.predict_cv(dt, c.accel_sigma_mps2**2)
        if kf.update_broadcast(z, r_pos, r_vel) > self._reset_gate:
            kf.start(z, r_pos, r_vel)
            self.resets += 1
        peer.state = msg
        peer.t = now
        self.messages += 1

    def estimate(self, truck: int, now: float) -> PeerEstimate | None:
        """Peer ``truck`` predicted to ``now``; ``None`` if never heard from."""
        peer = self._peers.get(truck)
        if peer is None:
            return None
        age = now - peer.t
        # filterpy's get_prediction (F P F^T + Q, constant velocity) written out for what is read of it:
        # the position, the velocity and the position block of P (tested equal to it)
        x0, x1, vx, vy = peer.kf.state
        p00, p01, p02, p03, _, p11, p12, p13, _, _, p22, p23, _, _, _, p33 = peer.kf.cov
        if age > 0.0:
            q = self.config.accel_sigma_mps2**2 * age**3 / 3.0
            x0, x1 = x0 + vx * age, x1 + vy * age
            p00, p11 = p00 + age * (2.0 * p02 + age * p22) + q, p11 + age * (2.0 * p13 + age * p33) + q
            p01 = p01 + age * (p03 + p12 + age * p23)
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
