"""Quadrotor rigid-body dynamics: one pure step, ``step(vehicle, state, commands, dt) -> state``.

Frames and units (DESIGN.md): world NED, body FRD, SI. ``q`` is Hamilton scalar-first
``(w, x, y, z)`` and maps body vectors to world (``v_w = q * v_b * conj(q)``).

Model (all in one RK4 step of length ``dt`` with quaternion renormalization at the end):

* Rotor speeds follow a first-order lag towards ``omega_idle + (omega_max - omega_idle) * u``
  (armed) or 0 (disarmed), time constant ``tau_up`` or ``tau_down`` chosen per rotor at the
  start of the step by the sign of the change. Within the step the speed is the *exact*
  exponential ``target + (omega0 - target) * exp(-t / tau)``, evaluated at the RK4 stage times,
  so the lag is integrated exactly and the rigid body sees the same thrust history whatever
  the step.
* Rotor ``i`` gives thrust ``k_f * omega_i**2`` along ``-z`` body at ``rotor_positions[i]`` and
  reaction torque ``rotor_directions[i] * k_m * omega_i**2`` about ``+z`` body.
* Translation (world NED): ``m * a = m * g * e_z + R(q) * (0, 0, -T) - drag_linear * (v - wind)
  + F_ext``.
* Rotation (body FRD), Newton-Euler with the full inertia tensor and the gyroscopic term:
  ``J * w_dot = tau_rotors + tau_ext - drag_angular * w - w x (J * w)``.
* Kinematics ``q_dot = 0.5 * q * (0, w_body)``.
* Ground: a plane at ``z = 0`` (NED: ``z >= 0`` is at or below ground). A step that ends at or
  below the plane puts the vehicle on the ground: ``z = 0``, zero velocity and body rates,
  attitude held (a perfectly inelastic, high-friction contact: no sinking, bouncing or
  drifting). While resting it lifts off as soon as the net upward force carries it above the
  plane within a step. ``State.on_ground`` reports the contact.
* Test stand (``stand=True``): the centre of mass is pinned (position and velocity held, no
  gravity, drag or ground effect on translation); the body rotates freely, as on a 3-DoF gimbal.

The step is plain Python floats and tuples (no numpy): per-vehicle and per-``dt`` constants
are precomputed once and cached (see :func:`make_stepper`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from geometry.quaternion import rotate
from sitl.vehicle import GRAVITY, Vehicle, inverse_inertia

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Rotor4 = tuple[float, float, float, float]

IDENTITY: Quat = (1.0, 0.0, 0.0, 0.0)
ZERO3: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class State:
    """Vehicle state.

    Attributes:
        position: m, world NED (``z < 0`` is above the ground plane).
        velocity: m/s, world NED.
        q: attitude, body -> world, Hamilton ``(w, x, y, z)``, unit norm.
        w_body: body rates, rad/s, body FRD.
        rotor_speed: rad/s, PX4 rotor order (always >= 0).
        on_ground: True while resting on the ground plane.
        time: simulation time, s.
    """

    position: Vec3
    velocity: Vec3
    q: Quat
    w_body: Vec3
    rotor_speed: Rotor4
    on_ground: bool = False
    time: float = 0.0


def _fast_state(
    position: Vec3,
    velocity: Vec3,
    q: Quat,
    w_body: Vec3,
    rotor_speed: Rotor4,
    on_ground: bool,
    time: float,
    _new: Callable[..., State] = object.__new__,  # type: ignore[assignment]
) -> State:
    # A frozen dataclass __init__ goes through object.__setattr__ per field; writing the
    # instance dict directly builds the same object about three times faster.
    s = _new(State)
    s.__dict__.update(
        position=position,
        velocity=velocity,
        q=q,
        w_body=w_body,
        rotor_speed=rotor_speed,
        on_ground=on_ground,
        time=time,
    )
    return s


def initial_state(
    vehicle: Vehicle,
    position: Sequence[float] = ZERO3,
    q: Sequence[float] = IDENTITY,
    w_body: Sequence[float] = ZERO3,
    on_ground: bool | None = None,
    *,
    velocity: Sequence[float] = ZERO3,
    rotor_speed: float | Sequence[float] = 0.0,
    time: float = 0.0,
) -> State:
    """A state at rest (unless ``velocity``/``w_body`` say otherwise).

    Args:
        vehicle: the vehicle (used for the rotor count).
        position: m, world NED. ``z >= 0`` is on (or below) the ground plane.
        q: attitude body -> world ``(w, x, y, z)``; normalized here.
        w_body: body rates, rad/s, FRD.
        on_ground: contact flag; ``None`` means ``position[2] >= 0``.
        velocity: m/s, world NED.
        rotor_speed: rad/s, one value for all rotors or one per rotor.
        time: s.

    Raises:
        ValueError: on a zero or non-finite quaternion or wrong vector lengths.
    """
    if len(position) != 3 or len(velocity) != 3 or len(w_body) != 3:
        raise ValueError("position, velocity and w_body need 3 components")
    qw, qx, qy, qz = (float(c) for c in q)
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    if not (math.isfinite(n) and n > 1e-12):
        raise ValueError(f"attitude quaternion must be finite and non-zero, got {tuple(q)}")
    if isinstance(rotor_speed, int | float):
        rs = tuple(float(rotor_speed) for _ in range(vehicle.rotor_count))
    else:
        rs = tuple(float(r) for r in rotor_speed)
    if len(rs) != vehicle.rotor_count:
        raise ValueError(f"rotor_speed needs {vehicle.rotor_count} values, got {len(rs)}")
    pos = (float(position[0]), float(position[1]), float(position[2]))
    if on_ground is None:
        on_ground = pos[2] >= 0.0
    if on_ground:
        pos = (pos[0], pos[1], 0.0)
    return State(
        position=pos,
        velocity=(float(velocity[0]), float(velocity[1]), float(velocity[2])),
        q=(qw / n, qx / n, qy / n, qz / n),
        w_body=(float(w_body[0]), float(w_body[1]), float(w_body[2])),
        rotor_speed=rs,  # type: ignore[arg-type]
        on_ground=bool(on_ground),
        time=float(time),
    )


StepFunction = Callable[..., State]

_CACHE: dict[tuple[int, float], tuple[Vehicle, StepFunction]] = {}


def step(
    vehicle: Vehicle,
    state: State,
    motor_commands: Sequence[float],
    dt: float,
    *,
    armed: bool = True,
    stand: bool = False,
    external_force_world: Sequence[float] = ZERO3,
    external_torque_body: Sequence[float] = ZERO3,
    wind_world: Sequence[float] = ZERO3,
) -> State:
    """Advance ``state`` by ``dt`` seconds (one RK4 step) and return the new state.

    Args:
        vehicle: vehicle parameters.
        state: current state.
        motor_commands: four normalized commands in [0, 1] (clamped), PX4 rotor order.
            Ignored while disarmed.
        dt: step, s (> 0). 1 ms is the design rate.
        armed: when False the rotor speed targets are 0 and the rotors spin down through the
            motor lag.
        stand: attitude test stand: centre of mass pinned, free to rotate, no ground.
        external_force_world: N, world NED, applied at the centre of mass (held over the step).
        external_torque_body: N*m, body FRD (held over the step).
        wind_world: air velocity, m/s, world NED; linear drag acts on ``velocity - wind``.

    Raises:
        ValueError: if ``dt`` is not positive (raised when the step function is built).
    """
    entry = _CACHE.get((id(vehicle), dt))
    if entry is None or entry[0] is not vehicle:
        fn = make_stepper(vehicle, dt)
        if len(_CACHE) > 256:
            _CACHE.clear()
        _CACHE[(id(vehicle), dt)] = (vehicle, fn)
    else:
        fn = entry[1]
    return fn(
        state,
        motor_commands,
        armed,
        stand,
        external_force_world,
        external_torque_body,
        wind_world,
    )


def make_stepper(vehicle: Vehicle, dt: float) -> StepFunction:
    """Build the step function for one vehicle and one ``dt`` with every constant precomputed.

    The returned callable has the positional signature
    ``fn(state, motor_commands, armed, stand, force_world, torque_body, wind_world) -> State``
    (same meaning as :func:`step`). Use it directly in tight loops.

    Raises:
        ValueError: if ``dt`` is not a positive finite number or the vehicle has not 4 rotors.
    """
    if not (isinstance(dt, int | float) and math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
    if vehicle.rotor_count != 4:
        raise ValueError("the dynamics step models quadrotors (4 rotors)")
    h = float(dt)
    h2 = 0.5 * h
    h6 = h / 6.0
    m = vehicle.mass
    inv_m = 1.0 / m
    g = GRAVITY
    kf_m = vehicle.k_f / m  # thrust per unit omega^2 per kg
    cl_m = vehicle.drag_linear / m
    ca = vehicle.drag_angular
    (J00, J01, J02), (J10, J11, J12), (J20, J21, J22) = vehicle.inertia
    (I00, I01, I02), (I10, I11, I12), (I20, I21, I22) = inverse_inertia(vehicle)
    (p1, p2, p3, p4) = vehicle.rotor_positions
    kf = vehicle.k_f
    km = vehicle.k_m
    d1, d2, d3, d4 = vehicle.rotor_directions
    # Rotor wrench per omega^2: r x (0, 0, -k_f) = (-y k_f, x k_f, 0); reaction d * k_m about z.
    ax1, ax2, ax3, ax4 = (-p1[1] * kf, -p2[1] * kf, -p3[1] * kf, -p4[1] * kf)
    ay1, ay2, ay3, ay4 = (p1[0] * kf, p2[0] * kf, p3[0] * kf, p4[0] * kf)
    az1, az2, az3, az4 = (d1 * km, d2 * km, d3 * km, d4 * km)
    idle = vehicle.omega_idle
    span = vehicle.omega_max - vehicle.omega_idle
    eh_up = math.exp(-h2 / vehicle.tau_up)
    ef_up = math.exp(-h / vehicle.tau_up)
    eh_dn = math.exp(-h2 / vehicle.tau_down)
    ef_dn = math.exp(-h / vehicle.tau_down)
    sqrt = math.sqrt
    new_state = _fast_state

    def stepper(
        state: State,
        cmds: Sequence[float],
        armed: bool,
        stand: bool,
        force: Sequence[float],
        torque: Sequence[float],
        wind: Sequence[float],
    ) -> State:
        # ---- motors: exact first-order lag; speeds at t0, t0 + h/2, t0 + h ----
        o1, o2, o3, o4 = state.rotor_speed
        if armed:
            u1, u2, u3, u4 = cmds
            t1 = idle + span * (0.0 if u1 < 0.0 else 1.0 if u1 > 1.0 else u1)
            t2 = idle + span * (0.0 if u2 < 0.0 else 1.0 if u2 > 1.0 else u2)
            t3 = idle + span * (0.0 if u3 < 0.0 else 1.0 if u3 > 1.0 else u3)
            t4 = idle + span * (0.0 if u4 < 0.0 else 1.0 if u4 > 1.0 else u4)
        else:
            t1 = t2 = t3 = t4 = 0.0
        e1 = o1 - t1
        e2 = o2 - t2
        e3 = o3 - t3
        e4 = o4 - t4
        if e1 <= 0.0:
            m1 = t1 + e1 * eh_up
            n1 = t1 + e1 * ef_up
        else:
            m1 = t1 + e1 * eh_dn
            n1 = t1 + e1 * ef_dn
        if e2 <= 0.0:
            m2 = t2 + e2 * eh_up
            n2 = t2 + e2 * ef_up
        else:
            m2 = t2 + e2 * eh_dn
            n2 = t2 + e2 * ef_dn
        if e3 <= 0.0:
            m3 = t3 + e3 * eh_up
            n3 = t3 + e3 * ef_up
        else:
            m3 = t3 + e3 * eh_dn
            n3 = t3 + e3 * ef_dn
        if e4 <= 0.0:
            m4 = t4 + e4 * eh_up
            n4 = t4 + e4 * ef_up
        else:
            m4 = t4 + e4 * eh_dn
            n4 = t4 + e4 * ef_dn
        fx, fy, fz = force
        tqx, tqy, tqz = torque
        # stage wrenches (thrust per kg; body torque incl. external) at start, middle, end
        s1, s2, s3, s4 = o1 * o1, o2 * o2, o3 * o3, o4 * o4
        Ta = kf_m * (s1 + s2 + s3 + s4)
        txa = ax1 * s1 + ax2 * s2 + ax3 * s3 + ax4 * s4 + tqx
        tya = ay1 * s1 + ay2 * s2 + ay3 * s3 + ay4 * s4 + tqy
        tza = az1 * s1 + az2 * s2 + az3 * s3 + az4 * s4 + tqz
        s1, s2, s3, s4 = m1 * m1, m2 * m2, m3 * m3, m4 * m4
        Tb = kf_m * (s1 + s2 + s3 + s4)
        txb = ax1 * s1 + ax2 * s2 + ax3 * s3 + ax4 * s4 + tqx
        tyb = ay1 * s1 + ay2 * s2 + ay3 * s3 + ay4 * s4 + tqy
        tzb = az1 * s1 + az2 * s2 + az3 * s3 + az4 * s4 + tqz
        s1, s2, s3, s4 = n1 * n1, n2 * n2, n3 * n3, n4 * n4
        Tc = kf_m * (s1 + s2 + s3 + s4)
        txc = ax1 * s1 + ax2 * s2 + ax3 * s3 + ax4 * s4 + tqx
        tyc = ay1 * s1 + ay2 * s2 + ay3 * s3 + ay4 * s4 + tqy
        tzc = az1 * s1 + az2 * s2 + az3 * s3 + az4 * s4 + tqz

        qw, qx, qy, qz = state.q
        wx, wy, wz = state.w_body

        # ---- rotation: RK4 on (q, w); stage k1 ----
        hx = J00 * wx + J01 * wy + J02 * wz
        hy = J10 * wx + J11 * wy + J12 * wz
        hz = J20 * wx + J21 * wy + J22 * wz
        mx = txa - (wy * hz - wz * hy) - ca * wx
        my = tya - (wz * hx - wx * hz) - ca * wy
        mz = tza - (wx * hy - wy * hx) - ca * wz
        k1wx = I00 * mx + I01 * my + I02 * mz
        k1wy = I10 * mx + I11 * my + I12 * mz
        k1wz = I20 * mx + I21 * my + I22 * mz
        k1qw = -0.5 * (qx * wx + qy * wy + qz * wz)
        k1qx = 0.5 * (qw * wx + qy * wz - qz * wy)
        k1qy = 0.5 * (qw * wy - qx * wz + qz * wx)
        k1qz = 0.5 * (qw * wz + qx * wy - qy * wx)
        # stage 2 at y + h/2 k1
        bw = qw + h2 * k1qw
        bx = qx + h2 * k1qx
        by = qy + h2 * k1qy
        bz = qz + h2 * k1qz
        vx_ = wx + h2 * k1wx
        vy_ = wy + h2 * k1wy
        vz_ = wz + h2 * k1wz
        hx = J00 * vx_ + J01 * vy_ + J02 * vz_
        hy = J10 * vx_ + J11 * vy_ + J12 * vz_
        hz = J20 * vx_ + J21 * vy_ + J22 * vz_
        mx = txb - (vy_ * hz - vz_ * hy) - ca * vx_
        my = tyb - (vz_ * hx - vx_ * hz) - ca * vy_
        mz = tzb - (vx_ * hy - vy_ * hx) - ca * vz_
        k2wx = I00 * mx + I01 * my + I02 * mz
        k2wy = I10 * mx + I11 * my + I12 * mz
        k2wz = I20 * mx + I21 * my + I22 * mz
        k2qw = -0.5 * (bx * vx_ + by * vy_ + bz * vz_)
        k2qx = 0.5 * (bw * vx_ + by * vz_ - bz * vy_)
        k2qy = 0.5 * (bw * vy_ - bx * vz_ + bz * vx_)
        k2qz = 0.5 * (bw * vz_ + bx * vy_ - by * vx_)
        # quaternions of stages 2 (b) and 3 (c) kept for the translational stages
        b2w, b2x, b2y, b2z = bw, bx, by, bz
        # stage 3 at y + h/2 k2
        bw = qw + h2 * k2qw
        bx = qx + h2 * k2qx
        by = qy + h2 * k2qy
        bz = qz + h2 * k2qz
        vx_ = wx + h2 * k2wx
        vy_ = wy + h2 * k2wy
        vz_ = wz + h2 * k2wz
        hx = J00 * vx_ + J01 * vy_ + J02 * vz_
        hy = J10 * vx_ + J11 * vy_ + J12 * vz_
        hz = J20 * vx_ + J21 * vy_ + J22 * vz_
        mx = txb - (vy_ * hz - vz_ * hy) - ca * vx_
        my = tyb - (vz_ * hx - vx_ * hz) - ca * vy_
        mz = tzb - (vx_ * hy - vy_ * hx) - ca * vz_
        k3wx = I00 * mx + I01 * my + I02 * mz
        k3wy = I10 * mx + I11 * my + I12 * mz
        k3wz = I20 * mx + I21 * my + I22 * mz
        k3qw = -0.5 * (bx * vx_ + by * vy_ + bz * vz_)
        k3qx = 0.5 * (bw * vx_ + by * vz_ - bz * vy_)
        k3qy = 0.5 * (bw * vy_ - bx * vz_ + bz * vx_)
        k3qz = 0.5 * (bw * vz_ + bx * vy_ - by * vx_)
        b3w, b3x, b3y, b3z = bw, bx, by, bz
        # stage 4 at y + h k3
        bw = qw + h * k3qw
        bx = qx + h * k3qx
        by = qy + h * k3qy
        bz = qz + h * k3qz
        vx_ = wx + h * k3wx
        vy_ = wy + h * k3wy
        vz_ = wz + h * k3wz
        hx = J00 * vx_ + J01 * vy_ + J02 * vz_
        hy = J10 * vx_ + J11 * vy_ + J12 * vz_
        hz = J20 * vx_ + J21 * vy_ + J22 * vz_
        mx = txc - (vy_ * hz - vz_ * hy) - ca * vx_
        my = tyc - (vz_ * hx - vx_ * hz) - ca * vy_
        mz = tzc - (vx_ * hy - vy_ * hx) - ca * vz_
        k4wx = I00 * mx + I01 * my + I02 * mz
        k4wy = I10 * mx + I11 * my + I12 * mz
        k4wz = I20 * mx + I21 * my + I22 * mz
        k4qw = -0.5 * (bx * vx_ + by * vy_ + bz * vz_)
        k4qx = 0.5 * (bw * vx_ + by * vz_ - bz * vy_)
        k4qy = 0.5 * (bw * vy_ - bx * vz_ + bz * vx_)
        k4qz = 0.5 * (bw * vz_ + bx * vy_ - by * vx_)

        nqw = qw + h6 * (k1qw + 2.0 * (k2qw + k3qw) + k4qw)
        nqx = qx + h6 * (k1qx + 2.0 * (k2qx + k3qx) + k4qx)
        nqy = qy + h6 * (k1qy + 2.0 * (k2qy + k3qy) + k4qy)
        nqz = qz + h6 * (k1qz + 2.0 * (k2qz + k3qz) + k4qz)
        nrm = 1.0 / sqrt(nqw * nqw + nqx * nqx + nqy * nqy + nqz * nqz)
        q_new = (nqw * nrm, nqx * nrm, nqy * nrm, nqz * nrm)
        w_new = (
            wx + h6 * (k1wx + 2.0 * (k2wx + k3wx) + k4wx),
            wy + h6 * (k1wy + 2.0 * (k2wy + k3wy) + k4wy),
            wz + h6 * (k1wz + 2.0 * (k2wz + k3wz) + k4wz),
        )
        rotor = (n1, n2, n3, n4)
        t_new = state.time + h

        if stand:
            return new_state(state.position, ZERO3, q_new, w_new, rotor, False, t_new)

        # ---- translation: RK4 on (p, v); the attitude at each stage is the rotation stage's ----
        px, py, pz = state.position
        ux, uy, uz = state.velocity
        wdx, wdy, wdz = wind
        gx = fx * inv_m
        gy = fy * inv_m
        gz = fz * inv_m + g
        # stage 1: attitude q
        a1x = -Ta * 2.0 * (qx * qz + qw * qy) - cl_m * (ux - wdx) + gx
        a1y = -Ta * 2.0 * (qy * qz - qw * qx) - cl_m * (uy - wdy) + gy
        a1z = -Ta * (qw * qw - qx * qx - qy * qy + qz * qz) - cl_m * (uz - wdz) + gz
        # stage 2
        v2x = ux + h2 * a1x
        v2y = uy + h2 * a1y
        v2z = uz + h2 * a1z
        a2x = -Tb * 2.0 * (b2x * b2z + b2w * b2y) - cl_m * (v2x - wdx) + gx
        a2y = -Tb * 2.0 * (b2y * b2z - b2w * b2x) - cl_m * (v2y - wdy) + gy
        a2z = -Tb * (b2w * b2w - b2x * b2x - b2y * b2y + b2z * b2z) - cl_m * (v2z - wdz) + gz
        # stage 3
        v3x = ux + h2 * a2x
        v3y = uy + h2 * a2y
        v3z = uz + h2 * a2z
        a3x = -Tb * 2.0 * (b3x * b3z + b3w * b3y) - cl_m * (v3x - wdx) + gx
        a3y = -Tb * 2.0 * (b3y * b3z - b3w * b3x) - cl_m * (v3y - wdy) + gy
        a3z = -Tb * (b3w * b3w - b3x * b3x - b3y * b3y + b3z * b3z) - cl_m * (v3z - wdz) + gz
        # stage 4
        v4x = ux + h * a3x
        v4y = uy + h * a3y
        v4z = uz + h * a3z
        a4x = -Tc * 2.0 * (bx * bz + bw * by) - cl_m * (v4x - wdx) + gx
        a4y = -Tc * 2.0 * (by * bz - bw * bx) - cl_m * (v4y - wdy) + gy
        a4z = -Tc * (bw * bw - bx * bx - by * by + bz * bz) - cl_m * (v4z - wdz) + gz

        npz = pz + h6 * (uz + 2.0 * (v2z + v3z) + v4z)
        nvz = uz + h6 * (a1z + 2.0 * (a2z + a3z) + a4z)
        if npz >= 0.0:
            # Ground contact (inelastic, no slip): on the plane, at rest, attitude held.
            q_rest = state.q if state.on_ground else q_new
            return new_state((px, py, 0.0), ZERO3, q_rest, ZERO3, rotor, True, t_new)
        return new_state(
            (
                px + h6 * (ux + 2.0 * (v2x + v3x) + v4x),
                py + h6 * (uy + 2.0 * (v2y + v3y) + v4y),
                npz,
            ),
            (
                ux + h6 * (a1x + 2.0 * (a2x + a3x) + a4x),
                uy + h6 * (a1y + 2.0 * (a2y + a3y) + a4y),
                nvz,
            ),
            q_new,
            w_new,
            rotor,
            False,
            t_new,
        )

    return stepper


def rotor_wrench(vehicle: Vehicle, rotor_speed: Sequence[float]) -> tuple[float, Vec3]:
    """Total thrust (N, along -z body) and rotor torque (N*m, body FRD) at given rotor speeds."""
    thrust = 0.0
    tx = ty = tz = 0.0
    for (x, y, _z), d, o in zip(
        vehicle.rotor_positions, vehicle.rotor_directions, rotor_speed, strict=True
    ):
        f = vehicle.k_f * o * o
        thrust += f
        tx += -y * f
        ty += x * f
        tz += d * vehicle.k_m * o * o
    return thrust, (tx, ty, tz)


def kinetic_energy(vehicle: Vehicle, state: State) -> float:
    """Translational plus rotational kinetic energy, J."""
    J = vehicle.inertia
    w = state.w_body
    v = state.velocity
    rot = sum(w[i] * J[i][j] * w[j] for i in range(3) for j in range(3))
    return 0.5 * vehicle.mass * (v[0] ** 2 + v[1] ** 2 + v[2] ** 2) + 0.5 * rot


def angular_momentum_world(vehicle: Vehicle, state: State) -> Vec3:
    """Angular momentum about the centre of mass in the world frame, kg*m^2/s: ``R(q) J w``."""
    J = vehicle.inertia
    w = state.w_body
    hb = tuple(J[i][0] * w[0] + J[i][1] * w[1] + J[i][2] * w[2] for i in range(3))
    return rotate(state.q, (hb[0], hb[1], hb[2]))
