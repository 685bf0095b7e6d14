"""Known head motions with closed-form truth, for the synthetic DK2 captures (``riftd.sim.dk2_capture``).

A motion is three smooth Euler angles (yaw about world +Y, pitch about +X, roll about +Z, applied in
that order: ``riftd.core.quat.from_euler_yxz``), so orientation and body angular velocity are exact
closed forms, plus an optional head translation. From them the IMU sees, in its own frame (DK2: +X right,
+Y up, +Z toward the wearer; world +Y up, -Z forward):

* gyro  = body angular velocity,
* accel = R^T (a_lin + g_up): specific force, (0, +9.81, 0) at rest,
* mag   = R^T m_earth.

``imu_motion`` gives these per 1 kHz sample, noise-free (the capture adds bias, noise and quantisation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from riftd.core import quat
from riftd.core.sensor import STANDARD_GRAVITY

F64 = NDArray[np.float64]

GRAVITY = STANDARD_GRAVITY  # (the DK2 FW itself uses 9.7859 only in raw mode)
MAG_EARTH_WORLD = (0.0, -0.42, -0.21)  # gauss: ~0.47 G, pointing north (-Z) and down, mid-latitude
SAMPLE_RATE_HZ = 1000


def _edge_integrals(s: F64, e: float) -> tuple[F64, F64, F64]:
    """Raised-cosine step S(s) rising 0 -> 1 over [0, e], and its first and second integrals from 0."""
    x = np.clip(s, 0.0, e)
    c = np.cos(np.pi * x / e)
    step = (1.0 - c) / 2
    i1 = x / 2 - e / (2 * np.pi) * np.sin(np.pi * x / e)
    i2 = x * x / 4 + e * e / (2 * np.pi**2) * (c - 1.0)
    past = np.maximum(s - e, 0.0)  # beyond the edge S = 1: I1 grows linearly, I2 quadratically
    i1_e = e / 2
    return step, i1 + past, i2 + i1_e * past + past * past / 2


@dataclass(frozen=True)
class Wave:
    """Sum of sines, sum(a * sin(2 pi f t + p)), times a smooth fade-in; value and derivatives.

    ``pulses`` add events sines cannot express (a spin burst, a drop and catch): each (start_s,
    duration_s, level) is a flat-top pulse in the SECOND derivative (rad/s^2 for angles, m/s^2 for a
    position) with raised-cosine edges of ``edge_s``; value and rate are its exact integrals, so truth
    stays closed-form. Build them with :func:`spin_pulses` and :func:`drop_pulses`.
    """

    terms: tuple[tuple[float, float, float], ...] = ()
    ramp: tuple[float, float] = (0.0, 0.0)  # fade in between these times (s); (0, 0) = always on
    rate: float = 0.0  # constant rate added (rad/s or m/s), not faded
    pulses: tuple[tuple[float, float, float], ...] = ()
    edge_s: float = 0.02

    def _env(self, t: F64) -> tuple[F64, F64, F64]:
        a, b = self.ramp
        if b <= a:
            one = np.ones_like(t)
            return one, 0 * t, 0 * t
        u = np.clip((t - a) / (b - a), 0.0, 1.0)
        inside = (t > a) & (t < b)
        k = 1.0 / (b - a)
        e = u * u * (3 - 2 * u)  # smoothstep
        de = np.where(inside, 6 * u * (1 - u) * k, 0.0)
        dde = np.where(inside, (6 - 12 * u) * k * k, 0.0)
        return e, de, dde

    def eval(self, t: F64) -> tuple[F64, F64, F64]:
        """(value, first derivative, second derivative) at times ``t`` [N] (s)."""
        s, ds, dds = 0 * t, 0 * t, 0 * t
        for amp, f, ph in self.terms:
            w = 2 * np.pi * f
            s = s + amp * np.sin(w * t + ph)
            ds = ds + amp * w * np.cos(w * t + ph)
            dds = dds - amp * w * w * np.sin(w * t + ph)
        e, de, dde = self._env(t)
        val = e * s + self.rate * t
        d1, d2 = de * s + e * ds + self.rate, dde * s + 2 * de * ds + e * dds
        for start, dur, level in self.pulses:  # level * (S(t - a) - S(t - b)) in the second derivative
            on, off = _edge_integrals(t - start, self.edge_s), _edge_integrals(t - start - dur, self.edge_s)
            val = val + level * (on[2] - off[2])
            d1 = d1 + level * (on[1] - off[1])
            d2 = d2 + level * (on[0] - off[0])
        return val, d1, d2


def spin_pulses(
    start_s: float, seconds: float, rate: float, edge_s: float = 0.05
) -> tuple[tuple[float, float, float], ...]:
    """Pulses (for a Wave with ``edge_s``) of a spin: the rate rises from 0 to ``rate`` (rad/s) over
    [start, start + 2 edge], holds, and falls back to 0 over the 2 edge before start + seconds."""
    acc = rate / edge_s
    return ((start_s, edge_s, acc), (start_s + seconds - 2 * edge_s, edge_s, -acc))


def drop_pulses(
    start_s: float, fall_s: float, catch_s: float, g: float | None = None
) -> tuple[tuple[float, float, float], ...]:
    """Pulses (for the vertical position Wave) of a drop and catch: linear acceleration -g for
    ``fall_s`` (free fall: the accelerometer reads ~0), then the catch brakes the fall back to rest over
    ``catch_s`` (the specific force peaks at g (1 + fall_s / catch_s)). The areas cancel, so the head
    ends at rest, ``g fall_s^2 / 2 (1 + catch_s / fall_s)`` lower."""
    g = GRAVITY if g is None else g
    return ((start_s, fall_s, -g), (start_s + fall_s, catch_s, g * fall_s / catch_s))


@dataclass(frozen=True)
class Motion:
    yaw: Wave = Wave()
    pitch: Wave = Wave()
    roll: Wave = Wave()
    position: tuple[Wave, Wave, Wave] = (Wave(), Wave(), Wave())  # head translation, metres (world)


_RAMP = (1.0, 2.0)  # demo motions start still for a second (lets fusion settle), then fade in
MOTIONS: dict[str, Motion] = {
    "still": Motion(),
    "demo": Motion(  # looking around: slow yaw sweeps, glances, nods, a little head tilt and sway
        yaw=Wave(((0.8, 0.11, 0.0), (0.25, 0.37, 1.0), (0.05, 1.3, 0.3)), _RAMP),
        pitch=Wave(((0.25, 0.23, 0.5), (0.06, 0.9, 0.0)), _RAMP),
        roll=Wave(((0.08, 0.17, 2.0), (0.02, 0.7, 1.0)), _RAMP),
        position=(
            Wave(((0.02, 0.5, 0.0),), _RAMP),
            Wave(((0.01, 0.7, 0.4),), _RAMP),
            Wave(((0.02, 0.3, 1.1),), _RAMP),
        ),
    ),
    "yaw_sweep": Motion(yaw=Wave(((1.2, 0.2, 0.0),), (0.5, 1.0))),
    "nod": Motion(pitch=Wave(((0.35, 0.5, 0.0),), (0.5, 1.0))),
    "tilt": Motion(roll=Wave(((0.3, 0.4, 0.0),), (0.5, 1.0))),
    "spin": Motion(yaw=Wave(rate=1.0)),  # constant 1 rad/s yaw
    "fast": Motion(  # quick turns up to ~10 rad/s
        yaw=Wave(((1.0, 1.5, 0.0),), (0.2, 0.5)), pitch=Wave(((0.4, 2.1, 0.0),), (0.2, 0.5))
    ),
    # The tracker's extreme cases on one timeline (EXTREME_EVENTS): a tilted head (23 deg pitch, 9 deg
    # roll) looking around; a 1 s yaw spin at 2800 deg/s, beyond the +-2000 deg/s ramp (the tilt splits
    # it over body Y, clipped, and body Z, not clipped, so clipping bends the rate's direction and costs
    # inclination, not only heading); a drop: 0.3 s of free fall caught at ~6 g. The 0.5 Hz yaw term
    # peaks (45 deg/s) as the capture's 2 s stall (dk2_capture.EXTREME_ARGS) starts and has come full
    # circle when it ends, so a tracker integrating the gap with the stale rate would jump far beyond
    # the true change.
    "extreme": Motion(
        yaw=Wave(
            ((0.3, 0.21, 0.0), (0.25, 0.5, 0.0)),
            (0.5, 1.5),
            pulses=spin_pulses(3.0, 1.0, float(np.radians(2800.0))),
            edge_s=0.05,
        ),
        pitch=Wave(((0.4, 0.0, np.pi / 2), (0.12, 0.33, 0.0)), (0.5, 1.5)),
        roll=Wave(((0.15, 0.0, np.pi / 2), (0.05, 0.27, 1.0)), (0.5, 1.5)),
        position=(Wave(), Wave(pulses=drop_pulses(6.0, 0.3, 0.06)), Wave()),
    ),
}
#: When "extreme" does what (device s): spin (rate > 0), fall (a_lin = -g), catch.
EXTREME_EVENTS = {"spin": (3.0, 4.0), "fall": (6.0, 6.3), "catch": (6.3, 6.38)}


@dataclass
class ImuMotion:
    """Ground truth per IMU sample (1 kHz): device time ``t`` [N] (s since the first sample),
    orientation ``q`` [N, 4] head->world (w, x, y, z), body angular velocity ``omega`` [N, 3] (rad/s),
    noise-free specific force ``accel`` [N, 3] (m/s^2) and magnetic field ``mag`` [N, 3] (gauss) in the
    IMU frame."""

    t: F64
    q: F64
    omega: F64
    accel: F64
    mag: F64

    def __len__(self) -> int:
        return len(self.t)


def imu_motion(
    motion: str | Motion, seconds: float, rate_hz: int = SAMPLE_RATE_HZ, linear: bool = True
) -> ImuMotion:
    """The truth of ``motion`` (a MOTIONS name or a Motion) over ``seconds`` at ``rate_hz``; ``linear``
    False leaves out the head's translation (accel is then gravity alone)."""
    m = MOTIONS[motion] if isinstance(motion, str) else motion
    n = max(1, round(seconds * rate_hz))
    t = np.arange(n, dtype=np.float64) / rate_hz
    (psi, dpsi, _), (th, dth, _), (ph, dph, _) = m.yaw.eval(t), m.pitch.eval(t), m.roll.eval(t)
    q = quat.from_euler_yxz(psi, th, ph)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    # Body rates of R = Ry(psi) Rx(th) Rz(ph): w_b = Rz^T (Rx^T (0, psi', 0) + (th', 0, 0)) + (0, 0, ph').
    u0, u1, u2 = dth, dpsi * np.cos(th), -dpsi * np.sin(th)
    c, s = np.cos(ph), np.sin(ph)
    omega = np.stack([c * u0 + s * u1, -s * u0 + c * u1, u2 + dph], -1)
    rot = quat.matrix_of_unit(q)
    a_world = np.stack([w.eval(t)[2] for w in m.position], -1) if linear else np.zeros((n, 3))
    f_world = a_world + np.array([0.0, GRAVITY, 0.0])
    accel = np.einsum("nji,nj->ni", rot, f_world)  # R^T f
    mag = np.einsum("nji,j->ni", rot, np.array(MAG_EARTH_WORLD))
    return ImuMotion(t, q, omega, accel, mag)
