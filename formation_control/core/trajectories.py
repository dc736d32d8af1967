"""Leader trajectories and the leader's own tracking law.

A trajectory gives, at time t (s), the reference (x_r, y_r, θ_r, v_r, ω_r, v̇_r, ω̇_r).
``circle`` and ``line`` are velocity references (the paper's leader only tracks v_d = 0.5 m/s,
ω_d = 1 rad/s from rest); ``figure_eight`` and ``waypoints`` are pose references.

Leader law (LeaderController), accelerations for the dynamic unicycle:

    a = v̇_r + k_v (v_c − v),      β = ω̇_r + k_ω (ω_c − ω),

with (v_c, ω_c) = (v_r, ω_r) for velocity references — for the paper's circle this is
a = 5 (0.5 − v), β = 5 (1 − ω) (doc/derivation.md §8) — and, for pose references, Kanayama's
tracking law on the pose error expressed in the leader's body frame,

    e_x = cos θ (x_r − x) + sin θ (y_r − y),  e_y = −sin θ (x_r − x) + cos θ (y_r − y),
    e_θ = wrap(θ_r − θ),
    v_c = v_r cos e_θ + k_x e_x,      ω_c = ω_r + v_r (k_y e_y + k_θ sin e_θ).
"""

import abc
import math

from formation_control.core.geometry import wrap_angle


class Trajectory(abc.ABC):
    """Base class; ``tracks_pose`` tells the leader law whether to close the pose loop."""

    tracks_pose = False

    @abc.abstractmethod
    def reference(self, t):
        """Return (x_r, y_r, θ_r, v_r, ω_r, v̇_r, ω̇_r) at time t."""

    def sample_path(self, duration, step):
        """Return [(x, y, θ)] along the reference for 0 ≤ t ≤ duration (for viewers)."""
        n = int(round(duration / step))
        return [self.reference(i * step)[:3] for i in range(n + 1)]


class Circle(Trajectory):
    """Constant speed v (m/s) and yaw rate ω (rad/s) from the start pose: radius v/ω."""

    def __init__(self, v=0.5, omega=1.0, x0=0.0, y0=0.0, theta0=0.0):
        self.v, self.omega = float(v), float(omega)
        self.x0, self.y0, self.theta0 = float(x0), float(y0), float(theta0)

    def reference(self, t):
        """Return the reference; the pose is the ideal circle from the start pose."""
        v, w, th0 = self.v, self.omega, self.theta0
        th = th0 + w * t
        if abs(w) > 1e-12:
            x = self.x0 + v / w * (math.sin(th) - math.sin(th0))
            y = self.y0 - v / w * (math.cos(th) - math.cos(th0))
        else:
            x = self.x0 + v * t * math.cos(th0)
            y = self.y0 + v * t * math.sin(th0)
        return x, y, th, v, w, 0.0, 0.0


class Line(Circle):
    """Straight line at speed v (m/s) along the start heading."""

    def __init__(self, v=0.5, x0=0.0, y0=0.0, theta0=0.0):
        super().__init__(v, 0.0, x0, y0, theta0)


class FigureEight(Trajectory):
    """Lemniscate of Gerono: x = x0 + A sin(Ωt), y = y0 + (A/2) sin(2Ωt), Ω = 2π/period.

    Its speed A Ω √(cos²Ωt + cos²2Ωt) never vanishes, so the heading is defined everywhere.
    """

    tracks_pose = True

    def __init__(self, size=2.0, period=30.0, x0=0.0, y0=0.0):
        self.size, self.period = float(size), float(period)
        self.x0, self.y0 = float(x0), float(y0)

    def reference(self, t):
        """Return the reference and its analytic derivatives."""
        a, om = self.size, 2.0 * math.pi / self.period
        s1, c1 = math.sin(om * t), math.cos(om * t)
        s2, c2 = math.sin(2 * om * t), math.cos(2 * om * t)
        dx, dy = a * om * c1, a * om * c2
        ddx, ddy = -a * om * om * s1, -2.0 * a * om * om * s2
        dddx, dddy = -a * om ** 3 * c1, -4.0 * a * om ** 3 * c2
        v2 = dx * dx + dy * dy
        v = math.sqrt(v2)
        cross = dx * ddy - dy * ddx
        w = cross / v2
        v_dot = (dx * ddx + dy * ddy) / v
        # ω̇ = (ẋ y⃛ − ẏ x⃛)/v² − 2 (ẋ ẍ + ẏ ÿ)(ẋ ÿ − ẏ ẍ)/v⁴
        w_dot = (dx * dddy - dy * dddx) / v2 - 2.0 * (dx * ddx + dy * ddy) * cross / (v2 * v2)
        return (self.x0 + a * s1, self.y0 + 0.5 * a * s2, math.atan2(dy, dx), v, w, v_dot,
                w_dot)


class Waypoints(Trajectory):
    """Polyline through the points at constant speed v; stops at the last point.

    The reference heading jumps at each corner (ω_r = 0 on segments); Kanayama's law turns
    the leader round the corner.
    """

    tracks_pose = True

    def __init__(self, points, v=0.5):
        pts = [(float(p[0]), float(p[1])) for p in points]
        if len(pts) < 2:
            raise ValueError('waypoints needs at least two points')
        self.points, self.v = pts, float(v)
        self._starts = [0.0]
        for (x0, y0), (x1, y1) in zip(pts, pts[1:]):
            length = math.hypot(x1 - x0, y1 - y0)
            if length == 0.0:
                raise ValueError('waypoints must not repeat a point')
            self._starts.append(self._starts[-1] + length / self.v)

    def reference(self, t):
        """Return the point on the polyline at time t."""
        pts, starts = self.points, self._starts
        seg = len(pts) - 2
        for i in range(len(pts) - 1):
            if t < starts[i + 1]:
                seg = i
                break
        (x0, y0), (x1, y1) = pts[seg], pts[seg + 1]
        th = math.atan2(y1 - y0, x1 - x0)
        if t >= starts[-1]:
            return x1, y1, th, 0.0, 0.0, 0.0, 0.0
        f = (t - starts[seg]) / (starts[seg + 1] - starts[seg])
        return x0 + f * (x1 - x0), y0 + f * (y1 - y0), th, self.v, 0.0, 0.0, 0.0


TRAJECTORIES = {'circle': Circle, 'line': Line, 'figure_eight': FigureEight,
                'waypoints': Waypoints}


class LeaderController:
    """The leader's tracking law (module docstring); gains in 1/s (k_v, k_ω, k_θ) and 1/m²."""

    def __init__(self, trajectory, k_v=5.0, k_omega=5.0, k_x=1.0, k_y=4.0, k_theta=2.0):
        self.trajectory = trajectory
        self.k_v, self.k_omega = float(k_v), float(k_omega)
        self.k_x, self.k_y, self.k_theta = float(k_x), float(k_y), float(k_theta)

    def step(self, meas, t):
        """Return (a, β) for the leader's measurement ``meas`` (RobotMeasurement) at time t."""
        xr, yr, thr, vr, wr, vr_dot, wr_dot = self.trajectory.reference(t)
        if self.trajectory.tracks_pose:
            c, s = math.cos(meas.theta), math.sin(meas.theta)
            dx, dy = xr - meas.x, yr - meas.y
            ex = c * dx + s * dy
            ey = -s * dx + c * dy
            eth = wrap_angle(thr - meas.theta)
            vc = vr * math.cos(eth) + self.k_x * ex
            wc = wr + vr * (self.k_y * ey + self.k_theta * math.sin(eth))
        else:
            vc, wc = vr, wr
        return (vr_dot + self.k_v * (vc - meas.v), wr_dot + self.k_omega * (wc - meas.omega))
