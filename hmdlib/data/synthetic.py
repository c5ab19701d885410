"""An embedded, procedural motion world on the SMPL-22 skeleton: hmdlib's default data, no downloads.

Each sequence is a chain of activity segments (:data:`ACTIVITY_NAMES`) blended over
:data:`BLEND_SECONDS` with a quintic smoothstep, so joint angles stay C2-smooth across transitions.
Every activity is written as anatomical joint angles (flexion, abduction, rotation) for the *left* side of
the body; the right side is its mirror image (``x -> -x``: the X angle is kept, the Y and Z angles change
sign). Angles become local rotations ``R = Rx(a_x) Ry(a_y) Rz(a_z) Rx(a_twist)`` (parent-relative, SMPL
frame: Y up, +Z forward, +X the body's left; the rest pose is the T-pose, so the arms are lowered by the
shoulder's Z angle).

Feet plant on the floor without skating or sinking by construction:

* horizontally, the root is *driven by the stance foot*: each frame the pelvis moves by minus the motion
  of the contact feet relative to the pelvis (weighted by their contact weights), so a foot with weight 1
  stays where it is, turning included; during the flight phase of running the pelvis keeps its smoothed
  stance velocity; the path is then smoothed over :data:`_ROOT_SMOOTH` seconds;
* a two-bone leg IK (hip and knee, the foot keeps its world orientation) then holds each foot on its
  footprint for its whole contact interval, so the weight hand-over at foot strike and toe-off does not
  slide either;
* vertically, the lowest floor point (the foot joints 10, 11 and the virtual heels of
  :func:`heel_positions`) is put on the floor ``y = 0``, plus a ballistic lift during flight.

Walking and running speed therefore *follow* from cadence and step length (as in people); the ``speed``
factor is the measured horizontal pelvis speed.

Ambiguity and information, on purpose:

* kicks and leg raises keep the pelvis still and use the *same* arm, trunk and head motion for the left
  and the right leg (the side is drawn, everything else is drawn the same way), so head and hands cannot
  tell which leg acts;
* standing weight shifts are counter-balanced by the trunk, so the head stays over the midline;
* head bob (from leg geometry) has twice the stride frequency and cannot tell the left step from the
  right; arm swing, consistent with the gait phase (the arm opposite the forward leg is forward), can, and
  some walks swing the arms little, so the gait phase is then readable only from the history of head bob.

Every frame carries its latent factors (``MotionSequence.factors``, arrays of shape [T]): ``activity``
(int code into :data:`ACTIVITY_NAMES`), ``phase`` (gait phase of the left leg, 0 at left foot strike,
for walk/run; progress of the current action cycle otherwise; in [0, 1)), ``stance_leg``,
``acting_leg`` (0 left, 1 right, -1 none), ``acting_hand`` (0 left, 1 right, 2 both, -1 none), ``speed``
(m/s), ``turn_rate`` (rad/s, about +Y), ``contact_left``/``contact_right`` (0/1), ``segment`` (index of
the segment in the sequence).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d

from hmdlib.data.motion import MotionSequence, Provenance
from hmdlib.errors import ConfigError
from hmdlib.skeleton import Skeleton, forward_kinematics

__all__ = [
    "ACTIVITY_NAMES",
    "BLEND_SECONDS",
    "JOINT_ANGLE_LIMITS_DEG",
    "generate_sequence",
    "generate_dataset",
    "sequence_seed",
    "heel_positions",
    "HEEL_BACK",
    "mirror_angles",
    "angles_to_rotations",
]

ACTIVITY_NAMES: tuple[str, ...] = ("stand", "walk", "run", "crouch", "reach", "wave", "kick", "leg_raise")
"""Activities; the ``activity`` factor holds indices into this tuple."""

BLEND_SECONDS = 0.45
"""Duration of the cross-fade between consecutive activity segments."""

JOINT_ANGLE_LIMITS_DEG: dict[str, float] = {
    "pelvis": 40.0,  # relative to the heading frame (tilt, roll, pelvic rotation)
    "hip": 125.0,
    "knee": 135.0,
    "ankle": 45.0,
    "foot": 40.0,
    "spine": 30.0,  # each of spine1, spine2, spine3
    "neck": 40.0,
    "head": 45.0,
    "collar": 25.0,
    "shoulder": 170.0,  # from the T-pose: 80-90 deg just to lower the arm
    "elbow": 140.0,
    "wrist": 70.0,
}
"""Largest geodesic angle of each joint's local rotation (degrees) the generator produces; the hinge
joints (knees, elbows) also never bend backwards by more than 5 degrees. Pelvis: the rotation relative
to the heading (yaw removed)."""

_PAIRS = ((1, 2), (4, 5), (7, 8), (10, 11), (13, 14), (16, 17), (18, 19), (20, 21))
_MIRROR_PERM = np.arange(22)
for _l, _r in _PAIRS:
    _MIRROR_PERM[_l], _MIRROR_PERM[_r] = _r, _l

# joint indices
_PELVIS, _SPINE = 0, (3, 6, 9)
_NECK, _HEAD = 12, 15
_HIP, _KNEE, _ANKLE, _TOE = (1, 2), (4, 5), (7, 8), (10, 11)
_COLLAR, _SHOULDER, _ELBOW, _WRIST = (13, 14), (16, 17), (18, 19), (20, 21)

# activity codes
STAND, WALK, RUN, CROUCH, REACH, WAVE, KICK, LEG_RAISE = range(8)
_SIDED = {REACH: 3, WAVE: 3, KICK: 2, LEG_RAISE: 2}  # number of side choices (left, right[, both])
_DURATION = {  # seconds, uniform
    STAND: (2.0, 6.0),
    WALK: (4.0, 12.0),
    RUN: (3.0, 7.0),
    CROUCH: (3.0, 6.0),
    REACH: (3.0, 7.0),
    WAVE: (2.0, 5.0),
    KICK: (2.0, 5.0),
    LEG_RAISE: (3.0, 6.0),
}
# activity Markov chain (rows: from, cols: to), gait-heavy like everyday motion
_TRANSITIONS = np.array(
    [
        # stand walk run crouch reach wave kick leg_raise
        [0.00, 0.40, 0.08, 0.12, 0.14, 0.10, 0.08, 0.08],
        [0.35, 0.00, 0.25, 0.06, 0.12, 0.10, 0.06, 0.06],
        [0.30, 0.60, 0.00, 0.00, 0.03, 0.03, 0.04, 0.00],
        [0.45, 0.30, 0.00, 0.00, 0.15, 0.05, 0.00, 0.05],
        [0.40, 0.35, 0.00, 0.10, 0.00, 0.10, 0.00, 0.05],
        [0.40, 0.35, 0.05, 0.05, 0.15, 0.00, 0.00, 0.00],
        [0.40, 0.30, 0.05, 0.00, 0.00, 0.05, 0.00, 0.20],
        [0.40, 0.30, 0.00, 0.05, 0.05, 0.00, 0.20, 0.00],
    ]
)
_TRANSITIONS = _TRANSITIONS / _TRANSITIONS.sum(1, keepdims=True)

_D = np.pi / 180.0


def _periodic(keys: Sequence[tuple[float, float]]) -> CubicSpline:
    """Periodic cubic spline through (phase, degrees) keys, phase in [0, 1); returns radians."""
    ph = np.array([k[0] for k in keys] + [1.0 + keys[0][0]])
    val = np.array([k[1] for k in keys] + [keys[0][1]]) * _D
    return CubicSpline(ph, val, bc_type="periodic")


# Gait curves of the left leg over its own phase (0 = foot strike), degrees, sagittal plane.
# Walking after Perry & Burnfield's normative curves (hip +25..-10, knee loading 15 and swing 60);
# running after Novacheck (1998): stance 35-40 %, swing knee flexion 90-100.
_WALK = {
    "hip": _periodic([(0.0, 24), (0.12, 21), (0.3, 6), (0.5, -9), (0.6, -4), (0.75, 19), (0.88, 27)]),
    "knee": _periodic(
        [(0.0, 6), (0.13, 20), (0.3, 10), (0.42, 10), (0.6, 42), (0.72, 64), (0.86, 36), (0.95, 12)]
    ),
    "ankle": _periodic(
        [(0.0, 6), (0.07, -4), (0.3, 7), (0.45, 10), (0.6, -14), (0.7, 0), (0.8, 14), (0.92, 15)]
    ),
    "toe": _periodic([(0.0, 0), (0.4, 5), (0.58, 25), (0.68, 8), (0.8, 0)]),
}
_RUN = {
    "hip": _periodic([(0.0, 30), (0.15, 14), (0.36, -12), (0.45, -8), (0.65, 32), (0.85, 42)]),
    "knee": _periodic([(0.0, 20), (0.12, 40), (0.36, 16), (0.5, 65), (0.7, 100), (0.88, 62), (0.95, 35)]),
    "ankle": _periodic([(0.0, 8), (0.12, 16), (0.34, -22), (0.5, -10), (0.8, 8), (0.92, 12)]),
    "toe": _periodic([(0.0, 0), (0.3, 15), (0.4, 10), (0.6, 0)]),
}
_DUTY = {WALK: 0.62, RUN: 0.36}
_DOUBLE = {WALK: 0.12, RUN: 0.05}  # cross-fade of the contact weights at foot strike and toe-off
HEEL_BACK = 0.05
"""Distance (m) of the virtual heel behind the ankle (:func:`heel_positions`)."""
_PLANT_RAMP = 0.2  # s, fade of the footprint correction out of contact into the swing
_PLANT_LEASH = 0.1  # m, how far the leg IK may pull a foot back onto its footprint
_ROOT_SMOOTH = 0.05  # s, Gaussian smoothing of the stance-driven pelvis path (the body's inertia)


def _smootherstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (u * (6.0 * u - 15.0) + 10.0)


def _keyed(tau: np.ndarray, times: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Piecewise smootherstep interpolation through keys (zero velocity at each key); clamped outside.

    tau: [T]; times: [K] increasing; values: [K, ...] -> [T, ...]
    """
    i = np.clip(np.searchsorted(times, tau, side="right") - 1, 0, len(times) - 2)
    u = _smootherstep((tau - times[i]) / np.maximum(times[i + 1] - times[i], 1e-9))
    u = u.reshape(u.shape + (1,) * (values.ndim - 1))
    return values[i] + (values[i + 1] - values[i]) * u


def _noise(rng: np.random.Generator, n: int, fps: float, seconds: float, dims: int = 1) -> np.ndarray:
    """Smooth unit-variance noise, correlation time ``seconds``: [n, dims]."""
    pad = int(4 * seconds * fps) + 1
    x = gaussian_filter1d(rng.standard_normal((n + 2 * pad, dims)), seconds * fps, axis=0)[pad:-pad]
    return x / max(float(x.std()), 1e-9)


def _rot(axis: int, a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R[..., axis, axis] = 1.0
    R[..., i, i], R[..., i, j], R[..., j, i], R[..., j, j] = c, -s, s, c
    return R


def angles_to_rotations(angles: np.ndarray) -> np.ndarray:
    """Local rotations from the generator's joint angles ``R = Rx(a0) Ry(a1) Rz(a2) Rx(a3)``.

    angles: shape=[..., 4] radians -> shape=[..., 3, 3] float64
    """
    a = np.asarray(angles, dtype=np.float64)
    return _rot(0, a[..., 0]) @ _rot(1, a[..., 1]) @ _rot(2, a[..., 2]) @ _rot(0, a[..., 3])


def mirror_angles(angles: np.ndarray) -> np.ndarray:
    """The left-right mirror image of a pose in the generator's angles (swap sides, negate Y and Z).

    angles: shape=[..., 22, 4] -> shape=[..., 22, 4]
    """
    out = np.asarray(angles)[..., _MIRROR_PERM, :].copy()
    out[..., 1:3] *= -1.0
    return out


class _Pose:
    """Anatomical joint-angle writer over T frames; ``side`` 0 = left, 1 = right (mirrored)."""

    def __init__(self, T: int):
        self.a = np.zeros((T, 22, 4))
        for side in (0, 1):  # arms hang down: the T-pose arm lowered by 90 degrees
            self._put(_SHOULDER[side], side, z=-np.pi / 2)

    def _put(self, j: int, side: int, x=0.0, y=0.0, z=0.0, tw=0.0):
        s = 1.0 if side == 0 else -1.0
        self.a[:, j, 0] += x
        self.a[:, j, 1] += s * y
        self.a[:, j, 2] += s * z
        self.a[:, j, 3] += tw

    def hip(self, side, flex=0.0, abd=0.0, rot=0.0):
        self._put(_HIP[side], side, x=-flex, z=abd, y=rot)

    def knee(self, side, flex):
        self._put(_KNEE[side], side, x=flex)

    def ankle(self, side, dorsi=0.0, inv=0.0):
        self._put(_ANKLE[side], side, x=-dorsi, z=inv)

    def toe(self, side, ext):
        self._put(_TOE[side], side, x=-ext)

    def shoulder(self, side, elev=0.0, flex=0.0, horiz=0.0, twist=0.0):
        """elev: abduction from the hanging arm (0 down, 90 T-pose); flex: forward swing; horiz: about +Y."""
        self._put(_SHOULDER[side], side, x=-flex, y=horiz, z=elev, tw=twist)

    def collar(self, side, elev=0.0, protract=0.0):
        self._put(_COLLAR[side], side, z=elev, y=protract)

    def elbow(self, side, flex):
        self._put(_ELBOW[side], side, y=-flex)

    def wrist(self, side, flex=0.0, dev=0.0):
        self._put(_WRIST[side], side, z=-flex, y=dev)

    def center(self, j, flex=0.0, bend=0.0, rot=0.0):
        """Pelvis/spine/neck/head: flex forward (+X), bend to the left (-Z... body's left), rot about +Y."""
        self.a[:, j, 0] += flex
        self.a[:, j, 1] += rot
        self.a[:, j, 2] += -bend

    def spine(self, flex=0.0, bend=0.0, rot=0.0):
        for j in _SPINE:
            self.center(j, flex / 3, bend / 3, rot / 3)


def _relaxed_arms(P: _Pose, rng_vals: np.ndarray, sides=(0, 1)):
    """Arms hanging with a slight abduction and elbow bend."""
    for s in sides:
        P.shoulder(s, elev=(8 + 3 * rng_vals[0]) * _D, flex=2 * _D)
        P.elbow(s, (20 + 10 * rng_vals[1]) * _D)
        P.collar(s, elev=-3 * _D)


def _stabilise_head(P: _Pose, rot: np.ndarray | float = 0.0, pitch: np.ndarray | float = 0.0):
    """Keep the gaze level: neck and head undo the trunk's pitch and rotation (vestibulo-collic reflex)."""
    trunk_flex = P.a[:, _PELVIS, 0] + P.a[:, list(_SPINE), 0].sum(1)
    trunk_rot = P.a[:, _PELVIS, 1] + P.a[:, list(_SPINE), 1].sum(1)
    for j, share in ((_NECK, 0.45), (_HEAD, 0.55)):
        P.a[:, j, 0] += share * (pitch - 0.85 * trunk_flex)
        P.a[:, j, 1] += share * (rot - 0.8 * trunk_rot)


@dataclass
class _Segment:
    activity: int
    start: float
    end: float
    side: int  # 0 left, 1 right, 2 both, -1 none
    p: dict = field(default_factory=dict)


@dataclass
class _Track:
    """What one segment contributes on the full time axis."""

    angles: np.ndarray  # [T, 22, 4]
    contact_w: np.ndarray  # [T, 2] weights for the root drive
    contact: np.ndarray  # [T, 2] 0/1
    flight: np.ndarray  # [T] vertical lift (m)
    yaw_rate: np.ndarray  # [T] rad/s
    cadence: np.ndarray  # [T] strides per second (gait only)
    phase: np.ndarray  # [T]
    stance: np.ndarray  # [T] int


def _draw_segment(rng: np.random.Generator, activity: int, start: float, side: int | None) -> _Segment:
    """Draw one segment's parameters. The draws never depend on the side (see module docstring)."""
    lo, hi = _DURATION[activity]
    dur = rng.uniform(lo, hi)
    drawn_side = int(rng.integers(_SIDED.get(activity, 1)))
    if activity not in _SIDED:
        drawn_side = -1
    u = rng.uniform(size=16)  # generic parameters in [0, 1), meaning per activity
    seed = int(rng.integers(2**31))  # for the segment's own noise
    return _Segment(
        activity, start, start + dur, drawn_side if side is None else side, {"u": u, "seed": seed}
    )


def _gait(seg: _Segment, t: np.ndarray, phase: np.ndarray, fps: float) -> _Track:
    T = len(t)
    act = seg.activity
    u = seg.p["u"]
    rng = np.random.default_rng(seg.p["seed"])
    curves = _WALK if act == WALK else _RUN
    run = act == RUN
    step = (0.75 + 0.45 * u[1]) if not run else (0.85 + 0.3 * u[1])  # step-length scale
    step = step * (1 + 0.06 * _noise(rng, T, fps, 1.5)[:, 0])
    arm_amp = (0.25 + 0.75 * u[2] if u[3] > 0.2 else 0.1 * u[2]) * (
        1.4 if run else 1.0
    )  # sometimes arms still
    P = _Pose(T)
    ph = [phase % 1.0, (phase + 0.5) % 1.0]
    for s in (0, 1):
        h = curves["hip"](ph[s])
        P.hip(s, flex=step * (h - 8 * _D) + 8 * _D, abd=0.0, rot=0.0)
        P.knee(s, curves["knee"](ph[s]) * (0.85 + 0.15 * step))
        P.ankle(s, curves["ankle"](ph[s]))
        P.toe(s, curves["toe"](ph[s]))
        # lateral sway over the stance foot: both hips roll together (a parallelogram keeps the feet apart)
        P.hip(s, abd=-(2.5 if not run else 1.5) * _D * np.sin(2 * np.pi * phase) * (1 if s == 0 else -1))
        # arm swing opposite to the leg on the same side; elbows bend more when running and when forward
        sw = -np.cos(2 * np.pi * ph[s])  # +1 when the same-side leg is back, i.e. this arm forward
        P.shoulder(s, elev=(9 + 3 * u[4]) * _D, flex=arm_amp * (18 * sw + 4) * _D)
        P.elbow(s, ((80 + 15 * u[5]) if run else (15 + 10 * u[5])) * _D + arm_amp * 8 * _D * (1 + sw))
        P.collar(s, elev=-3 * _D)
        P.wrist(s, flex=5 * _D)
    # pelvis: rotation with the forward leg, obliquity, tilt; thorax counter-rotates; gaze stabilised
    w2 = 2 * np.pi * phase
    P.center(
        _PELVIS, flex=(4 + 6 * run) * _D + 1.5 * _D * np.cos(2 * w2), rot=-(5 + 2 * run) * _D * np.cos(w2)
    )
    P.center(_PELVIS, bend=-3 * _D * np.sin(w2))
    P.spine(flex=(3 + 6 * run + 2 * u[6]) * _D, rot=(9 + 4 * run) * _D * np.cos(w2) * (0.5 + 0.5 * arm_amp))
    turn = np.clip(rng.normal(0, 0.35 if not run else 0.2), -0.8, 0.8) * (u[7] > 0.3)
    yaw_rate = turn + (0.12 if not run else 0.06) * _noise(rng, T, fps, 1.0)[:, 0]
    P.spine(bend=-(4 if run else 2) * yaw_rate * _D * 10)  # lean into turns
    _stabilise_head(P, rot=0.35 * yaw_rate, pitch=-(4 + 6 * u[8]) * _D)
    duty, dbl = _DUTY[act], _DOUBLE[act]
    w = np.zeros((T, 2))
    c = np.zeros((T, 2))
    for s in (0, 1):
        q = ph[s]
        w[:, s] = _smootherstep(q / dbl) * (1 - _smootherstep((q - (duty - dbl)) / dbl)) * (q < duty)
        c[:, s] = q < duty
    flight = np.zeros(T)
    if run:
        lift = 0.03 + 0.03 * u[9]
        for s in (0, 1):
            q = ph[s]
            in_f = (q >= duty) & (q < 0.5)
            flight += lift * in_f * np.sin(np.pi * (q - duty) / (0.5 - duty)) ** 2
    cadence = np.full(T, (0.82 + 0.2 * u[0]) if not run else (1.3 + 0.25 * u[0]))
    stance = np.where(
        c[:, 0] > c[:, 1], 0, np.where(c[:, 1] > c[:, 0], 1, np.where(w[:, 0] >= w[:, 1], 0, 1))
    )
    stance = np.where(c.sum(1) == 0, -1, stance)
    return _Track(P.a, w, c, flight, yaw_rate, cadence, phase % 1.0, stance)


def _envelope_cycles(
    tau: np.ndarray, dur: float, rng: np.random.Generator, rise: tuple, hold: tuple, rest: tuple, K: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Repeated action cycles 0 -> 1 (hold) -> 0 (rest) filling ``dur`` seconds.

    Returns the envelope [T], the cycle progress in [0, 1) [T] and each frame's cycle index [T]; each cycle
    also gets K uniform parameters (returned by the caller from ``rng``).
    """
    times, vals, starts = [0.0], [0.0], []
    now = rng.uniform(0.1, 0.4)
    times.append(now)
    vals.append(0.0)
    while True:
        r, h, z = rng.uniform(*rise), rng.uniform(*hold), rng.uniform(*rest)
        if now + 2 * r + h > dur - 0.2 and starts:
            break
        starts.append(now)
        times += [now + r, now + r + h, now + 2 * r + h]
        vals += [1.0, 1.0, 0.0]
        now += 2 * r + h + z
        if now > dur:
            break
    times.append(max(now, times[-1] + 0.1))
    vals.append(0.0)
    env = _keyed(tau, np.array(times), np.array(vals))
    starts_a = np.array(starts + [now])
    idx = np.clip(np.searchsorted(starts_a, tau, side="right") - 1, 0, len(starts) - 1)
    ends = starts_a[idx + 1]
    prog = np.clip((tau - starts_a[idx]) / np.maximum(ends - starts_a[idx], 1e-6), 0.0, 0.999)
    return env, prog, idx


def _standing_legs(P: _Pose, shift: np.ndarray, sway: np.ndarray, bend: np.ndarray | float = 0.0):
    """Both feet planted. shift in [-1, 1]: +1 = weight on the left leg; sway: [T, 2] AP/ML in radians."""
    for s in (0, 1):
        load = (1 + shift) / 2 if s == 0 else (1 - shift) / 2
        relax = (1 - load) * 10 * _D  # the unloaded knee unlocks; hip and ankle keep that foot flat
        P.hip(s, flex=relax / 2 - sway[:, 0], abd=-(shift * 3.5 * _D + sway[:, 1]) * (1 if s == 0 else -1))
        P.knee(s, relax + 3 * _D + bend)
        P.ankle(s, dorsi=relax / 2 + sway[:, 0] + 3 * _D + bend / 2)
    # the hips' roll moves the pelvis over the loaded foot; the trunk leans back so the head stays centred
    P.center(_PELVIS, bend=shift * 2 * _D, flex=-bend / 2)
    P.spine(bend=-shift * 5.5 * _D)


def _stand_like(seg: _Segment, t: np.ndarray, fps: float) -> _Track:
    """stand, crouch, reach, wave, kick, leg_raise: feet planted except the acting leg."""
    T = len(t)
    act, u, side = seg.activity, seg.p["u"], seg.side
    rng = np.random.default_rng(seg.p["seed"])
    tau = t - seg.start
    dur = seg.end - seg.start
    P = _Pose(T)
    sway = np.stack([0.6 * _D * _noise(rng, T, fps, 1.2)[:, 0], 0.5 * _D * _noise(rng, T, fps, 1.6)[:, 0]], 1)
    look = _noise(rng, T, fps, 1.0, 2)
    w = np.full((T, 2), 0.5)
    c = np.ones((T, 2))
    phase = np.clip(tau / dur, 0, 0.999)
    stance = np.full(T, -1)
    head_rot = 0.25 * look[:, 0]
    head_pitch = 0.08 * look[:, 1] - 5 * _D

    if act == STAND:
        # weight shifts: hold one leg for a few seconds, shift over ~0.8 s
        n = int(dur / 1.5) + 3
        times = np.cumsum(np.r_[-1.0, rng.uniform(1.5, 4.0, n)])
        target = rng.choice([-1.0, 1.0, 0.0], size=n + 2, p=[0.4, 0.4, 0.2])
        keys_t = np.stack([times, times + 0.8], 1).ravel()
        keys_v = np.stack([target[:-1], target[1:]], 1).ravel()
        shift = _keyed(tau, keys_t, keys_v) * (0.6 + 0.4 * u[0])
        _standing_legs(P, shift, sway)
        _relaxed_arms(P, u[1:3])
        P.spine(flex=2 * _D + sway[:, 0] * 0.5)
        w = np.stack([(1 + shift) / 2, (1 - shift) / 2], 1)
        stance = np.where(shift > 0.3, 0, np.where(shift < -0.3, 1, -1))
        arm_idle = _noise(rng, T, fps, 1.5, 2)
        for s in (0, 1):
            P.shoulder(s, flex=4 * _D * arm_idle[:, s])
            P.elbow(s, 4 * _D * (1 + arm_idle[:, s]))
        phase = (tau / 4.0) % 1.0
    elif act == CROUCH:
        env, prog, idx = _envelope_cycles(tau, dur, rng, (0.8, 1.4), (0.5, 2.0), (0.3, 1.0), 2)
        depth = (0.35 + 0.6 * rng.uniform(size=idx.max() + 1))[idx] * env
        thigh = 95 * _D * depth  # thigh angle from the vertical
        knee = 125 * _D * depth
        shank = knee - thigh  # forward tilt of the shank = ankle dorsiflexion with flat feet
        tilt = (10 + 25 * u[0]) * _D * depth
        for s in (0, 1):
            P.hip(s, flex=thigh + tilt, abd=8 * _D * depth)
            P.knee(s, knee)
            P.ankle(s, dorsi=shank)
        P.center(_PELVIS, flex=tilt)
        P.spine(flex=(15 + 15 * u[1]) * _D * depth)
        # arms forward for balance, or hands towards the knees
        fwd = u[2] > 0.5
        for s in (0, 1):
            P.shoulder(s, elev=10 * _D, flex=((55 + 25 * u[3]) if fwd else 25) * _D * depth + 2 * _D)
            P.elbow(s, (12 + (10 if fwd else 30) * depth) * _D)
            P.collar(s, elev=-3 * _D)
        phase = prog
        head_pitch = head_pitch + 10 * _D * depth
    elif act in (REACH, WAVE):
        hands = (0, 1) if side == 2 else (side,)
        other = () if side == 2 else (1 - side,)
        if act == REACH:
            env, prog, idx = _envelope_cycles(tau, dur, rng, (0.6, 1.1), (0.3, 1.2), (0.2, 0.8), 4)
            k = idx.max() + 1
            tg = rng.uniform(size=(k, 4))
            flex = (40 + 110 * tg[:, 0])[idx] * _D  # low forward ... overhead
            horiz = (-25 + 70 * tg[:, 1])[idx] * _D  # across the body ... to the side
            elbow = (5 + 30 * tg[:, 2])[idx] * _D
            low = (tg[:, 0] < 0.25)[idx] * (tg[:, 3] > 0.5)[idx]  # low reaches bend the trunk and knees
            for s in hands:
                P.shoulder(
                    s, elev=(10 + 15 * tg[idx, 1]) * _D * env + 8 * _D, flex=flex * env, horiz=horiz * env
                )
                P.elbow(s, elbow * env + 12 * _D * (1 - env))
                P.collar(s, elev=12 * _D * env * (flex > 100 * _D), protract=8 * _D * env)
                P.wrist(s, flex=-10 * _D * env)
            rot = 0.0 if side == 2 else (1 if side == 0 else -1) * 12 * _D * env * tg[idx, 1]
            P.spine(flex=(25 * _D * low + 5 * _D) * env, rot=-rot, bend=0.0)
            _standing_legs(P, np.zeros(T), sway, bend=20 * _D * low * env)
            P.center(_PELVIS, flex=15 * _D * low * env)
            head_pitch = head_pitch * (1 - env) + env * (np.pi / 2 - flex) * 0.35
            head_rot = head_rot * (1 - env)
        else:
            env, prog, idx = _envelope_cycles(tau, dur, rng, (0.4, 0.7), (1.0, 2.5), (0.3, 1.0), 2)
            freq = 1.6 + 1.2 * u[0]
            osc = np.sin(2 * np.pi * freq * tau)
            high = u[1]
            for s in hands:
                P.shoulder(s, elev=(75 + 40 * high) * _D * env + 8 * _D, flex=(15 + 20 * u[2]) * _D * env,
                           twist=-75 * _D * env)  # fmt: skip
                P.elbow(s, (85 - 45 * high + 25 * osc) * _D * env + 12 * _D * (1 - env))
                P.wrist(s, dev=10 * _D * osc * env)
                P.collar(s, elev=10 * _D * env * high)
            _standing_legs(P, np.zeros(T), sway)
            head_rot = head_rot * (1 - env)
            phase = (freq * tau) % 1.0
        for s in other:
            P.shoulder(s, elev=(8 + 3 * u[5]) * _D, flex=2 * _D)
            P.elbow(s, (20 + 10 * u[6]) * _D)
            P.collar(s, elev=-3 * _D)
        if act == REACH:
            phase = prog
    else:  # KICK, LEG_RAISE: the acting leg moves, the other one stands; upper body independent of the side
        leg = side
        if act == KICK:
            env, prog, idx = _envelope_cycles(tau, dur, rng, (0.35, 0.5), (0.05, 0.15), (0.4, 1.0), 2)
            k = idx.max() + 1
            height = (0.5 + 0.5 * rng.uniform(size=k))[idx]
            # chamber (knee up, bent) then extend the knee near the top, then retract: knee follows a bump
            snap = np.clip(np.sin(np.pi * np.clip((prog * 2.2 - 0.2) / 0.8, 0, 1)), 0, None) ** 2
            hip = (25 + 55 * height) * _D * env
            knee = (95 * _D * env) * (1 - 0.85 * snap) + 5 * _D
            ankle = -25 * _D * env
        else:
            env, prog, idx = _envelope_cycles(tau, dur, rng, (0.6, 1.0), (0.6, 1.8), (0.4, 1.0), 2)
            k = idx.max() + 1
            kind = rng.integers(3, size=k)[idx]  # 0 straight front raise, 1 knee raise, 2 side raise
            amt = (0.5 + 0.5 * rng.uniform(size=k))[idx]
            hip = np.where(kind == 0, 55, np.where(kind == 1, 85, 10)) * _D * amt * env
            knee = np.where(kind == 1, 90, 5) * _D * amt * env + 5 * _D
            ankle = np.where(kind == 1, -15, 0) * _D * env
            abd = np.where(kind == 2, 35, 0) * _D * amt * env
        P.hip(leg, flex=hip, abd=0.0 if act == KICK else abd)
        P.knee(leg, knee)
        P.ankle(leg, dorsi=ankle + 3 * _D)
        P.knee(1 - leg, 5 * _D + 6 * _D * env)
        P.ankle(1 - leg, dorsi=3 * _D + 3 * _D * env)
        for s in (0, 1):  # identical, symmetric balance arms for either leg
            P.shoulder(s, elev=(10 + 25 * u[4] * env) * _D, flex=(2 + 15 * u[5] * env) * _D)
            P.elbow(s, (12 + 30 * u[6] * env) * _D)
            P.collar(s, elev=-3 * _D)
        P.spine(flex=(2 - 8 * env * u[7]) * _D)  # lean back a little for balance
        w = np.zeros((T, 2))
        w[:, 1 - leg] = 1.0
        c = np.ones((T, 2))
        c[:, leg] = env < 0.05
        stance = np.full(T, 1 - leg)
        phase = prog
        head_pitch = head_pitch - 5 * _D * env
    _stabilise_head(P, rot=head_rot, pitch=head_pitch)
    z = np.zeros(T)
    return _Track(P.a, w, c, z, z.copy(), z.copy(), phase % 1.0, stance)


def _parse_activities(activities: Sequence[str]) -> list[tuple[int, int | None]]:
    sides = {"left": 0, "right": 1, "both": 2}
    out = []
    for item in activities:
        name, _, qual = str(item).partition(":")
        if name not in ACTIVITY_NAMES:
            raise ConfigError(f"activities: unknown activity {name!r}; known: {', '.join(ACTIVITY_NAMES)}")
        code = ACTIVITY_NAMES.index(name)
        if qual:
            ok = ("left", "right", "both") if _SIDED.get(code) == 3 else ("left", "right")
            if code not in _SIDED or qual not in ok:
                raise ConfigError(
                    f"activities: {item!r}: side {qual!r} not allowed (allowed: {ok if code in _SIDED else 'none'})"
                )
            out.append((code, sides[qual]))
        else:
            out.append((code, None))
    return out


def _plan(rng: np.random.Generator, duration: float, activities: Sequence[str] | None) -> list[_Segment]:
    plan = None if activities is None else _parse_activities(activities)
    if plan is not None and not plan:
        raise ConfigError("activities: must name at least one activity (or be None)")
    segs: list[_Segment] = []
    now, k = 0.0, 0
    act = int(rng.choice([STAND, WALK], p=[0.4, 0.6]))
    while now < duration:
        side = None
        if plan is not None:
            act, side = plan[k % len(plan)]
        seg = _draw_segment(rng, act, now, side)
        segs.append(seg)
        now = seg.end
        k += 1
        act = int(rng.choice(len(ACTIVITY_NAMES), p=_TRANSITIONS[act]))  # drawn either way: same stream
    segs[-1].end = max(segs[-1].end, duration)
    return segs


def _drive_root(q_feet: np.ndarray, yaw: np.ndarray, w: np.ndarray, fps: float) -> np.ndarray:
    """Horizontal pelvis path that keeps the weighted contact feet still.

    q_feet: [T, 2, 3] feet relative to the pelvis in the heading frame; yaw: [T]; w: [T, 2] -> [T, 2] (x, z)
    """
    c, s = np.cos(yaw), np.sin(yaw)
    # world offset of each foot from the pelvis (rotation about +Y)
    ox = c[:, None] * q_feet[..., 0] + s[:, None] * q_feet[..., 2]
    oz = -s[:, None] * q_feet[..., 0] + c[:, None] * q_feet[..., 2]
    d_off = np.stack([np.diff(ox, axis=0), np.diff(oz, axis=0)], -1)  # [T-1, 2 feet, 2]
    wm = 0.5 * (w[1:] + w[:-1])
    total = wm.sum(1, keepdims=True)
    contact = np.clip(total, 0, 1)
    stance_step = -(wm[..., None] * d_off).sum(1) / np.maximum(total, 1e-6)  # [T-1, 2]
    sigma = 0.3 * fps
    smooth = gaussian_filter1d(contact * stance_step, sigma, axis=0, mode="nearest") / np.maximum(
        gaussian_filter1d(contact, sigma, axis=0, mode="nearest"), 1e-6
    )
    step = contact * stance_step + (1 - contact) * smooth
    return np.concatenate([np.zeros((1, 2)), np.cumsum(step, 0)], 0)


def heel_positions(global_poses: torch.Tensor | np.ndarray, skeleton: Skeleton | None = None) -> np.ndarray:
    """World positions of the two virtual heels (left, right), the feet's rear contact points.

    SMPL-22 has no heel joint; the heel is :data:`HEEL_BACK` metres behind the ankle, level with the
    foot joint in the rest pose (a flat foot touches the floor with heel and ball), carried by the ankle.
    global_poses: shape=[..., 22, 4, 4] (e.g. ``MotionSequence.global_poses()``) -> shape=[..., 2, 3] float64
    """
    G = np.asarray(global_poses, dtype=np.float64)
    off = (skeleton or Skeleton.smpl_mean()).offsets.numpy()
    out = []
    for a, f in zip(_ANKLE, _TOE, strict=True):
        heel = np.array([0.0, off[f, 1], -HEEL_BACK])
        out.append(G[..., a, :3, :3] @ heel + G[..., a, :3, 3])
    return np.stack(out, -2)


def _floor_points(G: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """Heights of the points that can touch the floor (heels, foot joints): [T, 4]."""
    return np.concatenate([heel_positions(G, skeleton)[..., 1], G[:, list(_TOE), 1, 3]], -1)


def _minimal_rotation(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Smallest rotation taking direction u onto direction v (Rodrigues): [..., 3] x2 -> [..., 3, 3]."""
    u = u / np.linalg.norm(u, axis=-1, keepdims=True)
    v = v / np.linalg.norm(v, axis=-1, keepdims=True)
    axis = np.cross(u, v)
    sin = np.linalg.norm(axis, axis=-1)
    cos = np.clip((u * v).sum(-1), -1.0, 1.0)
    k = axis / np.maximum(sin, 1e-12)[..., None]
    K = np.zeros(u.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    ang = np.arctan2(sin, cos)[..., None, None]
    return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * (K @ K)


def _contact_offsets(toe_xz: np.ndarray, contact: np.ndarray, weight: np.ndarray, fps: float) -> np.ndarray:
    """Horizontal correction that keeps a foot on its footprint while it is in contact.

    toe_xz: [T, 2] world position of the foot joint; contact: [T] bool; weight: [T] its contact weight.
    The footprint is where the foot is when it first carries its full weight in a contact interval; the
    foot stays there for the whole interval (loading response and push-off included) unless the pose
    would pull it more than :data:`_PLANT_LEASH` metres away (long blends between activities): then it is
    dragged along (a soft leash, smooth in time). Outside contact the correction fades in and out over up
    to :data:`_PLANT_RAMP` seconds (half the swing when the swing is shorter). -> [T, 2], ``footprint - toe_xz``
    """
    T = len(contact)
    delta = np.zeros((T, 2))
    edges = np.diff(np.r_[0, contact.astype(np.int8), 0])
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)  # contact in [start, end)
    if len(starts) == 0:
        return delta
    c = _PLANT_LEASH
    step = np.diff(toe_xz, axis=0).tolist()  # plain floats: this loop runs once per contact frame
    for a, b in zip(starts, ends, strict=True):
        wa = weight[a:b]
        k0 = a + int(np.argmax(wa >= wa.max() - 1e-3))
        for sign, order in ((1, range(k0 + 1, b)), (-1, range(k0 - 1, a - 1, -1))):
            dx = dz = 0.0
            for t in order:
                m = step[t - 1] if sign > 0 else step[t]
                dx, dz = dx - sign * m[0], dz - sign * m[1]  # footprint held still
                shrink = (1.0 + ((dx * dx + dz * dz) / (c * c)) ** 4) ** -0.125  # soft leash
                dx, dz = dx * shrink, dz * shrink
                delta[t] = dx, dz
    frames = np.arange(T)
    far = 10**9
    gaps = zip([-far, *ends], [*starts, far], strict=True)
    for g, (e, st) in enumerate(gaps):
        lo, hi = max(e, 0), min(st, T)
        if hi <= lo:
            continue
        f = frames[lo:hi]
        ramp = max(min(_PLANT_RAMP * fps, 0.5 * (st - e + 1)), 1.0)
        acc = np.zeros((hi - lo, 2))
        if g > 0:
            acc += (1 - _smootherstep((f - (e - 1)) / ramp))[:, None] * delta[e - 1]
        if g < len(starts):
            acc += (1 - _smootherstep((st - f) / ramp))[:, None] * delta[st]
        delta[lo:hi] = acc
    return delta


def _plant_feet(
    local: np.ndarray,
    root: np.ndarray,
    contact: np.ndarray,
    weight: np.ndarray,
    flight: np.ndarray,
    skeleton: Skeleton,
    fps: float,
) -> np.ndarray:
    """Two-bone leg IK (hip and knee; the foot keeps its world orientation) so that each foot joint stays on
    its footprint during contact (:func:`_contact_offsets`). Heights do not change.

    local: [T, 22, 3, 3] (pelvis already in the world); root: [T, 3] (its height is updated in place so
    the lowest floor point stays at ``flight`` [T]); contact: [T, 2] bool; weight: [T, 2] contact
    weights -> new local rotations
    """
    local, root = local.copy(), root  # root's height is updated in place
    off = skeleton.offsets.numpy()
    G = forward_kinematics(torch.from_numpy(local), torch.from_numpy(root), skeleton).numpy()
    footprint = [
        G[:, f, [0, 2], 3] + _contact_offsets(G[:, f, [0, 2], 3], contact[:, s], weight[:, s], fps)
        for s, f in enumerate(_TOE)
    ]
    for it in range(3):  # the knee's hinge is not exactly perpendicular to the leg: a second pass converges
        if it:
            G = forward_kinematics(torch.from_numpy(local), torch.from_numpy(root), skeleton).numpy()
        for s in (0, 1):
            h, k, a, f = _HIP[s], _KNEE[s], _ANKLE[s], _TOE[s]
            d = footprint[s] - G[:, f, [0, 2], 3]
            move = np.abs(d).max(1) > 1e-7
            if not move.any():
                continue
            H, K, A = G[:, h, :3, 3], G[:, k, :3, 3], G[:, a, :3, 3]
            target = A.copy()
            target[:, [0, 2]] += d
            l1, l2 = np.linalg.norm(off[k]), np.linalg.norm(off[a])
            # a soft cap below full extension, so an unreachable target does not snap the knee straight
            reach = 0.999 * (l1 + l2)
            dist = reach - np.logaddexp(0.0, 400.0 * (reach - np.linalg.norm(target - H, axis=1))) / 400.0
            dist = np.maximum(dist, abs(l1 - l2) + 1e-4)
            cur = np.arccos(np.clip(((H - K) * (A - K)).sum(1) / (l1 * l2), -1, 1))  # interior knee angle
            want = np.arccos(np.clip((l1**2 + l2**2 - dist**2) / (2 * l1 * l2), -1, 1))
            flex = np.arcsin(np.clip(local[:, k, 2, 1], -1, 1))  # current flexion (pure hinge about x)
            dflex = np.maximum(cur - want, -flex)  # never hyperextend
            dflex = np.where(move, dflex, 0.0)
            R_knee = local[:, k] @ _rot(0, dflex)
            R_hip_g = G[:, h, :3, :3]
            A_new = H + np.einsum("tij,tj->ti", R_hip_g, off[k] + np.einsum("tij,j->ti", R_knee, off[a]))
            R_delta = _minimal_rotation(A_new - H, target - H)
            R_delta[~move] = np.eye(3)
            R_hip_g_new = R_delta @ R_hip_g
            local[:, h] = np.swapaxes(G[:, 0, :3, :3], -1, -2) @ R_hip_g_new
            local[:, k] = R_knee
            local[:, a] = np.swapaxes(R_hip_g_new @ R_knee, -1, -2) @ G[:, a, :3, :3]  # foot keeps its pose
    # where a leg could not reach, its foot rose: put the lowest floor point back
    G = forward_kinematics(torch.from_numpy(local), torch.from_numpy(root), skeleton).numpy()
    root[:, 1] -= _floor_points(G, skeleton).min(1) - flight
    return local


def generate_sequence(
    duration_s: float,
    seed: int,
    fps: float = 30.0,
    activities: Sequence[str] | None = None,
    *,
    skeleton: Skeleton | None = None,
    name: str | None = None,
    mirror_acting_legs: bool | Sequence[int] = False,
) -> MotionSequence:
    """One procedural motion sequence, deterministic given ``seed``.

    duration_s: seconds (> 0); seed: int; fps: frame rate of the output;
    activities: None for a random activity chain (a Markov chain over :data:`ACTIVITY_NAMES`), or names
    played in this order (cycled to fill the duration), each optionally qualified by a side,
    ``"kick:left"``, ``"wave:both"``. The random draws do not depend on the side, so e.g.
    ``["kick:left"]`` and ``["kick:right"]`` with the same seed differ only in the legs.
    mirror_acting_legs: the same sequence with the other leg acting in every kick and leg raise (``True``) or
    in those of the given segment indices (the ``segment`` factor); every random draw is the same: the body
    that the headset cannot tell from this one (:mod:`hmdlib.data.synthetic_truth`).
    -> MotionSequence with T = round(duration_s * fps) frames and the factors listed in the module docstring.
    """
    if not (np.isfinite(duration_s) and duration_s > 0):
        raise ConfigError(f"duration_s must be positive and finite, got {duration_s}")
    if not (np.isfinite(fps) and fps > 0):
        raise ConfigError(f"fps must be positive and finite, got {fps}")
    skeleton = skeleton or Skeleton.smpl_mean()
    rng = np.random.default_rng(seed)
    T = max(int(round(duration_s * fps)), 2)
    t = np.arange(T) / fps
    segs = _plan(rng, T / fps, activities)
    if mirror_acting_legs is not False:  # after planning, so the random stream is untouched
        chosen = range(len(segs)) if mirror_acting_legs is True else set(mirror_acting_legs)
        for i in chosen:
            if 0 <= i < len(segs) and segs[i].activity in (KICK, LEG_RAISE):
                segs[i].side = 1 - segs[i].side

    # partition of unity: segment i fades in at its start and out at its end
    bounds = np.array([s.start for s in segs[1:]])
    edge = _smootherstep((t[:, None] - bounds[None, :]) / BLEND_SECONDS + 0.5)  # [T, n-1]
    ones, zeros = np.ones((T, 1)), np.zeros((T, 1))
    W = np.concatenate([ones, edge], 1) - np.concatenate([edge, zeros], 1)  # [T, n]

    # one gait phase for the whole sequence, so walk <-> run blends keep the legs in step
    gait_segs = [i for i, s in enumerate(segs) if s.activity in (WALK, RUN)]
    cadence = np.full(T, 0.9)
    if gait_segs:
        cad = np.zeros(T)
        wsum = np.zeros(T)
        for i in gait_segs:
            u0 = segs[i].p["u"][0]
            cad += W[:, i] * ((0.82 + 0.2 * u0) if segs[i].activity == WALK else (1.3 + 0.25 * u0))
            wsum += W[:, i]
        cadence = np.where(wsum > 1e-6, cad / np.maximum(wsum, 1e-6), np.nan)
        idx = np.where(np.isfinite(cadence), np.arange(T), 0)
        np.maximum.accumulate(idx, out=idx)
        cadence = cadence[idx]
        cadence = np.where(np.isfinite(cadence), cadence, 0.9)
    phase0 = rng.uniform()
    phase = phase0 + np.concatenate([[0.0], np.cumsum(cadence[:-1])]) / fps

    tracks = [_gait(s, t, phase, fps) if s.activity in (WALK, RUN) else _stand_like(s, t, fps) for s in segs]
    active = np.argmax(W, 1)
    angles = sum(W[:, i, None, None] * tr.angles for i, tr in enumerate(tracks))
    # per-person style, the same for both sides (keeps the left/right ambiguity): unlocked knees (the
    # ankle dorsiflexes as much, so the feet stay flat) and more bent elbows; own stream, so the
    # activity plan does not depend on it
    knee_bend, elbow_bend = np.random.default_rng([int(seed), 0x57]).uniform([0.0, 0.0], [9.0, 15.0]) * _D
    for s in (0, 1):
        angles[:, _KNEE[s], 0] += knee_bend
        angles[:, _ANKLE[s], 0] -= knee_bend
        angles[:, _ELBOW[s], 1] -= (1 if s == 0 else -1) * elbow_bend
    cw = sum(W[:, i, None] * tr.contact_w for i, tr in enumerate(tracks))
    contact = sum(W[:, i, None] * tr.contact for i, tr in enumerate(tracks)) > 0.5
    flight = sum(W[:, i] * tr.flight for i, tr in enumerate(tracks))
    yaw_rate = sum(W[:, i] * tr.yaw_rate for i, tr in enumerate(tracks))

    local = angles_to_rotations(angles)  # [T, 22, 3, 3], pelvis relative to the heading
    G0 = forward_kinematics(torch.from_numpy(local), torch.zeros(T, 3, dtype=torch.float64), skeleton).numpy()
    rel = G0[..., :3, 3]  # [T, 22, 3], pelvis at the origin, heading frame
    yaw = rng.uniform(0, 2 * np.pi) + np.concatenate([[0.0], np.cumsum(yaw_rate[:-1])]) / fps
    xz = _drive_root(rel[:, list(_TOE)], yaw, cw, fps) + rng.uniform(-1.0, 1.0, size=2)
    xz = gaussian_filter1d(xz, _ROOT_SMOOTH * fps, axis=0, mode="nearest")
    height = -_floor_points(G0, skeleton).min(1) + flight
    root = np.stack([xz[:, 0], height, xz[:, 1]], 1)
    local[:, 0] = _rot(1, yaw) @ local[:, 0]
    local = _plant_feet(local, root, contact, cw, flight, skeleton, fps)

    vel = np.gradient(xz, axis=0) * fps
    speed = gaussian_filter1d(np.linalg.norm(vel, axis=1), 0.15 * fps, mode="nearest")
    act_codes = np.array([s.activity for s in segs])[active]
    sides = np.array([s.side for s in segs])[active]
    factors = {
        "activity": act_codes.astype(np.int64),
        "phase": np.choose(active, [tr.phase for tr in tracks]).astype(np.float32) % 1.0,
        "stance_leg": np.choose(active, [tr.stance for tr in tracks]).astype(np.int64),
        "acting_leg": np.where(np.isin(act_codes, (KICK, LEG_RAISE)), sides, -1).astype(np.int64),
        "acting_hand": np.where(np.isin(act_codes, (REACH, WAVE)), sides, -1).astype(np.int64),
        "speed": speed.astype(np.float32),
        "turn_rate": yaw_rate.astype(np.float32),
        "contact_left": contact[:, 0].astype(np.int64),
        "contact_right": contact[:, 1].astype(np.int64),
        "segment": active.astype(np.int64),
    }
    return MotionSequence(
        name=name or f"synthetic_{seed}",
        local_rotations=torch.from_numpy(local.astype(np.float32)),
        root_position=torch.from_numpy(root.astype(np.float32)),
        fps=float(fps),
        provenance=Provenance(
            source="synthetic", dataset="synthetic", licence="MIT (generated)", source_fps=float(fps)
        ),
        skeleton=skeleton,
        factors=factors,
    )


def generate_dataset(
    minutes: float = 30.0, seed: int = 0, fps: float = 30.0, sequence_seconds: tuple[float, float] = (20, 60)
) -> list[MotionSequence]:
    """About ``minutes`` of synthetic motion as sequences of ``sequence_seconds`` (uniform) each.

    Deterministic given ``seed``; sequence i uses the seed ``SeedSequence([seed, i])``, so a larger
    dataset starts with the same sequences (except the last, which is cut to the total).
    -> list of MotionSequence named ``synthetic_{seed}_{i:03d}``
    """
    if not (np.isfinite(minutes) and minutes > 0):
        raise ConfigError(f"minutes must be positive and finite, got {minutes}")
    lo, hi = sequence_seconds
    if not (0 < lo <= hi):
        raise ConfigError(f"sequence_seconds must be (min, max) with 0 < min <= max, got {sequence_seconds}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 2**31]))
    total, out, i = minutes * 60.0, [], 0
    while total > 1e-9:
        dur = min(float(rng.uniform(lo, hi)), total)
        if dur < 2.0 / fps:
            break
        out.append(generate_sequence(dur, sequence_seed(seed, i), fps, name=f"synthetic_{seed}_{i:03d}"))
        total -= dur
        i += 1
    return out


def sequence_seed(seed: int, index: int) -> int:
    """The seed of sequence ``index`` of ``generate_dataset(seed=seed)``."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])
