"""Unicycle robot dynamics of the seed paper's eq. (2), integrated with fixed-step RK4.

Pure Python (no rclpy): the simulator node and the offline closed loop both step robots
through this module, which is what makes a lockstep run reproduce the offline loop exactly.

Model (doc/derivation.md §1), for one robot with effective input ũ = (I + Δ)u, u = [a, β]
(m/s², rad/s²) and disturbance π = [π_x, π_y, π_θ]:

    p̈ = ã e(θ) + ω J ṗ + π_xy,        θ̈ = β̃ + π_θ,

with e(θ) = (cos θ, sin θ) and J the rotation by +90°. A planar disturbance with a lateral
component makes the robot slip sideways (``slip=True``, eq. (2) literally, six states
x, y, θ, ẋ, ẏ, ω). Eq. (2) has no lateral friction: the lateral speed v⊥ = ṗ·e⊥(θ) integrates
the sideways disturbance, v̇⊥ = π_xy·e⊥(θ), without bound, and once |v⊥| exceeds the speed of
the follower's reference point its heading (the formation's internal dynamics) has no
equilibrium and it turns round (doc/derivation.md §1, §4). ``slip_damping`` c (1/s) adds the
tyres' lateral friction, a viscous −c v⊥ along e⊥(θ):

    p̈ = ã e(θ) + ω J ṗ + π_xy − c v⊥ e⊥(θ),    so  v̇⊥ = π_xy·e⊥(θ) − c v⊥,

which bounds |v⊥| by max|π_xy·e⊥| / c. c = 0 (the default, here and in scenarios) is eq. (2)
literally, bit for bit. With ``slip=False`` the
planar disturbance is projected on the heading and the robot keeps the rolling constraint
(five states x, y, θ, v, ω with v̇ = ã + π_xy·e(θ)).

The kinematic model (``model='kinematic'``) takes velocity commands (v_c, ω_c): a base whose
own wheel-speed loop tracks them, ideally (``velocity_lag`` τ = 0: v = v_c, ω = ω_c over the
step, exact arcs) or with a first-order lag (τ > 0, s):

    ẋ = v cos θ,  ẏ = v sin θ,  θ̇ = ω,  v̇ = (v_c − v)/τ,  ω̇ = (ω_c − ω)/τ   (RK4).

It has no slip, fluctuation or disturbance: those belong to the dynamic model.
"""

import math
import random

TWO_PI = 2.0 * math.pi


class Disturbance:
    """π(t) = offset + amplitude · sin(2π f t + phase), per axis (x, y, θ).

    The paper's eq. (36): leader amplitude 0.5 and f = 1 Hz, followers 0.2 and f = 0.5 Hz,
    equal on all three axes. Units: m/s² (x, y) and rad/s² (θ).
    """

    __slots__ = ('amplitude', 'frequency', 'phase', 'offset', 'coefficients')

    def __init__(self, amplitude=(0.0, 0.0, 0.0), frequency=0.0, phase=0.0,
                 offset=(0.0, 0.0, 0.0)):
        self.amplitude = tuple(float(a) for a in amplitude)
        self.frequency = float(frequency)
        self.phase = float(phase)
        self.offset = tuple(float(o) for o in offset)
        # (2π f, phase, a_x, a_y, a_θ, o_x, o_y, o_θ) for inlined evaluations (the RK4 loop);
        # 2π f t is evaluated as (2π f) t either way, so both give the same bits
        self.coefficients = ((TWO_PI * self.frequency, self.phase) + self.amplitude
                             + self.offset)

    def __call__(self, t):
        """Return (π_x, π_y, π_θ) at time t (s)."""
        s = math.sin(TWO_PI * self.frequency * t + self.phase)
        ax, ay, at = self.amplitude
        ox, oy, ot = self.offset
        return ox + ax * s, oy + ay * s, ot + at * s


def draw_fluctuation(seed, robot_name, half_range=0.15):
    """Draw Δ = diag(ε, ε') once per robot, uniform in [-half_range, half_range] (eq. (35)).

    The paper's 0.3·rand() − 0.15 is half_range = 0.15. Seeded per (seed, robot_name), so the
    simulator node and the offline loop draw the same values.
    """
    rng = random.Random(f'{seed}:{robot_name}')
    return (2.0 * half_range * rng.random() - half_range,
            2.0 * half_range * rng.random() - half_range)


class UnicycleRobot:
    """One robot: state, parameter fluctuation, disturbance; stepped with RK4.

    ``state`` is always reported as (x, y, θ, ẋ, ẏ, ω): world-frame position, heading, world-frame
    velocity and yaw rate. θ is not wrapped (it is the integral of ω).
    """

    def __init__(self, x=0.0, y=0.0, theta=0.0, v=0.0, omega=0.0, v_lat=0.0,
                 fluctuation=(0.0, 0.0), disturbance=None, slip=True, model='dynamic',
                 velocity_lag=0.0, slip_damping=0.0):
        if model not in ('dynamic', 'kinematic'):
            raise ValueError(f"model must be 'dynamic' or 'kinematic', got {model!r}")
        if not (math.isfinite(velocity_lag) and velocity_lag >= 0.0):
            raise ValueError(f'velocity_lag must be finite and >= 0, got {velocity_lag!r}')
        self.model = model
        self.velocity_lag = float(velocity_lag)
        self.slip = bool(slip)
        if not (math.isfinite(slip_damping) and slip_damping >= 0.0):
            raise ValueError(f'slip_damping must be finite and >= 0, got {slip_damping!r}')
        # the lateral friction rate c (1/s); 0 is eq. (2) literally
        self.slip_friction = float(slip_damping)
        self.fluctuation = (float(fluctuation[0]), float(fluctuation[1]))
        self.disturbance = disturbance if disturbance is not None else Disturbance()
        c, s = math.cos(theta), math.sin(theta)
        if not self.slip:
            v_lat = 0.0
        self._initial = (float(x), float(y), float(theta),
                         v * c - v_lat * s, v * s + v_lat * c, float(omega))
        self.reset()

    def reset(self):
        """Return to the initial state."""
        self.state = self._initial

    # --- derivatives ---------------------------------------------------------------------------
    def _deriv_noslip(self, st, t, a, b):
        # (x, y, θ, v, ω): ẋ = v cos θ, ẏ = v sin θ, v̇ = ã + π_xy·e(θ), ω̇ = β̃ + π_θ
        _, _, th, v, w = st
        c, s = math.cos(th), math.sin(th)
        px, py, pt = self.disturbance(t)
        return (v * c, v * s, w, a + px * c + py * s, b + pt)

    def step(self, command, t0, duration, substeps=1):
        """Advance by ``duration`` seconds from time ``t0`` holding ``command`` constant.

        ``command`` is (a, β) for the dynamic model, (v, ω) for the kinematic one. Fixed-step
        RK4 with ``substeps`` equal steps (zero-order hold of the input over the period).
        """
        h = duration / substeps
        if self.model == 'kinematic':
            self._step_kinematic(command, h, substeps)
            return
        eps_a, eps_b = self.fluctuation
        a = (1.0 + eps_a) * command[0]
        b = (1.0 + eps_b) * command[1]
        if self.slip:
            if self.slip_friction:
                self.state = self._rk4_slip_friction(self.state, a, b, t0, h, substeps)
            else:
                self.state = self._rk4_slip(self.state, a, b, t0, h, substeps)
            return
        x, yy, th, vx, vy, w = self.state
        y = (x, yy, th, vx * math.cos(th) + vy * math.sin(th), w)
        f = self._deriv_noslip
        half = 0.5 * h
        sixth = h / 6.0
        for j in range(substeps):
            t = t0 + j * h
            k1 = f(y, t, a, b)
            k2 = f(tuple(y[i] + half * k1[i] for i in range(5)), t + half, a, b)
            k3 = f(tuple(y[i] + half * k2[i] for i in range(5)), t + half, a, b)
            k4 = f(tuple(y[i] + h * k3[i] for i in range(5)), t + h, a, b)
            y = tuple(y[i] + sixth * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
                      for i in range(5))
        x, yy, th, v, w = y
        self.state = (x, yy, th, v * math.cos(th), v * math.sin(th), w)

    def _rk4_slip(self, state, a, b, t0, h, substeps):
        """RK4 of the literal eq. (2), unrolled (this is the simulator's hot loop).

        Positions and heading integrate the velocities; the velocity derivatives are
        ẍ = ã cos θ − ω ẏ + π_x, ÿ = ã sin θ + ω ẋ + π_y, ω̇ = β̃ + π_θ.
        """
        x, y, th, vx, vy, w = state
        # π(t) = o + a sin(2π f t + phase) evaluated inline (Disturbance.__call__, same bits)
        wd, ph, dax, day, dat, dox, doy, dot = self.disturbance.coefficients
        cos, sin = math.cos, math.sin
        half = 0.5 * h
        sixth = h / 6.0
        sd = sin(wd * t0 + ph)
        for j in range(substeps):
            t = t0 + j * h
            # π(t): the previous substep's π(t + h)
            ax1 = a * cos(th) - w * vy + (dox + dax * sd)
            ay1 = a * sin(th) + w * vx + (doy + day * sd)
            aw1 = b + (dot + dat * sd)
            # stage 2 at t + h/2 with state + h/2 k1
            th2, vx2, vy2, w2 = th + half * w, vx + half * ax1, vy + half * ay1, w + half * aw1
            sd = sin(wd * (t + half) + ph)
            px, py, pt = dox + dax * sd, doy + day * sd, dot + dat * sd
            ax2 = a * cos(th2) - w2 * vy2 + px
            ay2 = a * sin(th2) + w2 * vx2 + py
            aw2 = b + pt
            th3, vx3, vy3, w3 = th + half * w2, vx + half * ax2, vy + half * ay2, w + half * aw2
            ax3 = a * cos(th3) - w3 * vy3 + px
            ay3 = a * sin(th3) + w3 * vx3 + py
            aw3 = b + pt
            th4, vx4, vy4, w4 = th + h * w3, vx + h * ax3, vy + h * ay3, w + h * aw3
            sd = sin(wd * (t0 + (j + 1) * h) + ph)
            ax4 = a * cos(th4) - w4 * vy4 + (dox + dax * sd)
            ay4 = a * sin(th4) + w4 * vx4 + (doy + day * sd)
            aw4 = b + (dot + dat * sd)
            x += sixth * (vx + 2.0 * vx2 + 2.0 * vx3 + vx4)
            y += sixth * (vy + 2.0 * vy2 + 2.0 * vy3 + vy4)
            th += sixth * (w + 2.0 * w2 + 2.0 * w3 + w4)
            vx += sixth * (ax1 + 2.0 * ax2 + 2.0 * ax3 + ax4)
            vy += sixth * (ay1 + 2.0 * ay2 + 2.0 * ay3 + ay4)
            w += sixth * (aw1 + 2.0 * aw2 + 2.0 * aw3 + aw4)
        return x, y, th, vx, vy, w

    def _rk4_slip_friction(self, state, a, b, t0, h, substeps):
        """RK4 of eq. (2) with the lateral friction −c v⊥ e⊥(θ), unrolled as ``_rk4_slip``.

        With v⊥ = −ẋ sin θ + ẏ cos θ: ẍ = ã cos θ − ω ẏ + π_x + c v⊥ sin θ,
        ÿ = ã sin θ + ω ẋ + π_y − c v⊥ cos θ, ω̇ = β̃ + π_θ.
        """
        x, y, th, vx, vy, w = state
        c = self.slip_friction
        wd, ph, dax, day, dat, dox, doy, dot = self.disturbance.coefficients
        cos, sin = math.cos, math.sin
        half = 0.5 * h
        sixth = h / 6.0
        sd = sin(wd * t0 + ph)
        for j in range(substeps):
            t = t0 + j * h
            ct, st = cos(th), sin(th)
            f = c * (vy * ct - vx * st)
            ax1 = a * ct - w * vy + (dox + dax * sd) + f * st
            ay1 = a * st + w * vx + (doy + day * sd) - f * ct
            aw1 = b + (dot + dat * sd)
            th2, vx2, vy2, w2 = th + half * w, vx + half * ax1, vy + half * ay1, w + half * aw1
            sd = sin(wd * (t + half) + ph)
            px, py, pt = dox + dax * sd, doy + day * sd, dot + dat * sd
            ct, st = cos(th2), sin(th2)
            f = c * (vy2 * ct - vx2 * st)
            ax2 = a * ct - w2 * vy2 + px + f * st
            ay2 = a * st + w2 * vx2 + py - f * ct
            aw2 = b + pt
            th3, vx3, vy3, w3 = th + half * w2, vx + half * ax2, vy + half * ay2, w + half * aw2
            ct, st = cos(th3), sin(th3)
            f = c * (vy3 * ct - vx3 * st)
            ax3 = a * ct - w3 * vy3 + px + f * st
            ay3 = a * st + w3 * vx3 + py - f * ct
            aw3 = b + pt
            th4, vx4, vy4, w4 = th + h * w3, vx + h * ax3, vy + h * ay3, w + h * aw3
            sd = sin(wd * (t0 + (j + 1) * h) + ph)
            ct, st = cos(th4), sin(th4)
            f = c * (vy4 * ct - vx4 * st)
            ax4 = a * ct - w4 * vy4 + (dox + dax * sd) + f * st
            ay4 = a * st + w4 * vx4 + (doy + day * sd) - f * ct
            aw4 = b + (dot + dat * sd)
            x += sixth * (vx + 2.0 * vx2 + 2.0 * vx3 + vx4)
            y += sixth * (vy + 2.0 * vy2 + 2.0 * vy3 + vy4)
            th += sixth * (w + 2.0 * w2 + 2.0 * w3 + w4)
            vx += sixth * (ax1 + 2.0 * ax2 + 2.0 * ax3 + ax4)
            vy += sixth * (ay1 + 2.0 * ay2 + 2.0 * ay3 + ay4)
            w += sixth * (aw1 + 2.0 * aw2 + 2.0 * aw3 + aw4)
        return x, y, th, vx, vy, w

    def _step_kinematic(self, command, h, substeps):
        if self.velocity_lag > 0.0:
            self._step_lagged(command, h, substeps)
            return
        # Unicycle kinematics (eq. (1)) with the commanded (v, ω), exact arc integration.
        v, w = float(command[0]), float(command[1])
        x, y, th = self.state[0], self.state[1], self.state[2]
        for _ in range(substeps):
            if abs(w) > 1e-12:
                x += v / w * (math.sin(th + w * h) - math.sin(th))
                y -= v / w * (math.cos(th + w * h) - math.cos(th))
            else:
                x += v * h * math.cos(th)
                y += v * h * math.sin(th)
            th += w * h
        self.state = (x, y, th, v * math.cos(th), v * math.sin(th), w)

    def _step_lagged(self, command, h, substeps):
        # (x, y, θ, v, ω) with v, ω following the command through a first-order lag (RK4)
        vc, wc = float(command[0]), float(command[1])
        rate = 1.0 / self.velocity_lag
        x, y, th, vx, vy, w = self.state
        v = vx * math.cos(th) + vy * math.sin(th)
        cos, sin = math.cos, math.sin
        half, sixth = 0.5 * h, h / 6.0
        for _ in range(substeps):
            dv1, dw1 = (vc - v) * rate, (wc - w) * rate
            th2, v2, w2 = th + half * w, v + half * dv1, w + half * dw1
            dv2, dw2 = (vc - v2) * rate, (wc - w2) * rate
            th3, v3, w3 = th + half * w2, v + half * dv2, w + half * dw2
            dv3, dw3 = (vc - v3) * rate, (wc - w3) * rate
            th4, v4, w4 = th + h * w3, v + h * dv3, w + h * dw3
            dv4, dw4 = (vc - v4) * rate, (wc - w4) * rate
            x += sixth * (v * cos(th) + 2.0 * v2 * cos(th2) + 2.0 * v3 * cos(th3)
                          + v4 * cos(th4))
            y += sixth * (v * sin(th) + 2.0 * v2 * sin(th2) + 2.0 * v3 * sin(th3)
                          + v4 * sin(th4))
            th += sixth * (w + 2.0 * w2 + 2.0 * w3 + w4)
            v += sixth * (dv1 + 2.0 * dv2 + 2.0 * dv3 + dv4)
            w += sixth * (dw1 + 2.0 * dw2 + 2.0 * dw3 + dw4)
        self.state = (x, y, th, v * math.cos(th), v * math.sin(th), w)

    def effective_input(self, command):
        """Return ũ = (I + Δ)u, the acceleration the robot actually gets."""
        return ((1.0 + self.fluctuation[0]) * command[0],
                (1.0 + self.fluctuation[1]) * command[1])


def odom_fields(state):
    """Express a state as the Odometry fields the simulator publishes (REP 105).

    Returns (x, y, q_z, q_w, v, v_lat, ω): pose in the world frame as a yaw-only quaternion,
    twist in the body frame (v = ṗ·e(θ) forward, v_lat = ṗ·e⊥(θ) lateral slip speed).
    """
    x, y, th, vx, vy, w = state
    c, s = math.cos(th), math.sin(th)
    return (x, y, math.sin(0.5 * th), math.cos(0.5 * th),
            vx * c + vy * s, -vx * s + vy * c, w)
