"""Per-robot odometry frames (REP 105 ``<robot>/odom``) expressed in the common frame.

A robot's driver or localisation publishes odometry in a frame of its own; the formation laws
need every robot in one common frame (``world_frame``). ``OdomFrames`` holds the static
transform of each such frame F: the pose (x_F, y_F, θ_F) of F in the common frame, so that a
pose (x, y, θ) in F is, in the common frame,

    x' = x_F + cos θ_F x − sin θ_F y,   y' = y_F + sin θ_F x + cos θ_F y,   θ' = θ_F + θ.

The twist of nav_msgs/Odometry is in the body frame (child_frame_id) and does not change.
Pure: no rclpy.
"""

import math


class OdomFrames:
    """Static transforms {frame: (x_F, y_F, θ_F)} of odometry frames into the common frame.

    Args:
        frames: the frame names (e.g. ``['robot2/odom']``).
        offsets: flat [x_F, y_F, θ_F, ...] (m, m, rad), three entries per frame.
        world_frame: the common frame (it cannot be one of ``frames``).

    Raises:
        ValueError: naming ``odom_frames`` or ``odom_frame_offsets`` and the reason.
    """

    def __init__(self, frames=(), offsets=(), world_frame='world'):
        frames, offsets = list(frames or []), list(offsets or [])
        if len(offsets) != 3 * len(frames):
            raise ValueError(f'odom_frame_offsets: needs [x, y, theta] per frame of '
                             f'odom_frames ({3 * len(frames)} numbers), got {len(offsets)}')
        for value in offsets:
            if isinstance(value, bool) or not isinstance(value, (int, float)) or \
                    not math.isfinite(value):
                raise ValueError(f'odom_frame_offsets: must be finite numbers, got {value!r}')
        self.table = {}
        for k, frame in enumerate(frames):
            if not isinstance(frame, str) or not frame or frame == world_frame:
                raise ValueError(f'odom_frames: {frame!r} is not a frame other than '
                                 f'{world_frame!r}')
            if frame in self.table:
                raise ValueError(f'odom_frames: {frame!r} is listed twice')
            x, y, th = (float(v) for v in offsets[3 * k:3 * k + 3])
            self.table[frame] = (x, y, math.cos(th), math.sin(th), math.sin(0.5 * th),
                                 math.cos(0.5 * th))

    def __contains__(self, frame):
        """Return True when ``frame`` has a transform."""
        return frame in self.table

    def to_common(self, frame, fields):
        """Return Odometry fields (x, y, q_z, q_w, v, v_lat, ω) of ``frame`` in the common frame.

        The yaw-only quaternion is composed with the frame's: q' = q_F ⊗ q.
        """
        x0, y0, c, s, qz0, qw0 = self.table[frame]
        x, y, qz, qw, v, v_lat, w = fields
        return (x0 + c * x - s * y, y0 + s * x + c * y, qw0 * qz + qz0 * qw,
                qw0 * qw - qz0 * qz, v, v_lat, w)
