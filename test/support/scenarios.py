"""Malformed scenario files: a mutation of the paper scenario and the key it breaks."""

import copy


def mutate(data, path, value):
    """Return a deep copy of ``data`` with the dotted ``path`` set (or deleted for DELETE)."""
    out = copy.deepcopy(data)
    node = out
    keys = path.split('.')
    for k in keys[:-1]:
        node = node[k]
    if value is DELETE:
        del node[keys[-1]]
    else:
        node[keys[-1]] = value
    return out


DELETE = object()
MALFORMED = [
    ('duration', 'thirty', 'duration'),
    ('duration', -5.0, 'duration'),
    ('duration', float('nan'), 'duration'),
    ('control_period', 0, 'control_period'),
    ('integration_step', 0.003, 'integration_step'),      # 10 ms is not a multiple of 3 ms
    ('integration_step', 0.02, 'integration_step'),       # longer than the period
    ('time_mode', 'fast', 'time_mode'),
    ('seed', 1.5, 'seed'),
    ('slip', 'yes', 'slip'),
    ('robot_radius', -0.05, 'robot_radius'),
    ('fluctuation_range', 1.5, 'fluctuation_range'),
    ('robots', DELETE, 'robots'),
    ('robots', [], 'robots'),
    ('robots.robot2.leader', 'robot9', 'robots.robot2.leader'),        # unknown robot
    ('robots.robot2.leader', 'robot2', 'robots.robot2.leader'),        # follows itself
    ('robots.robot2.desired', DELETE, 'robots.robot2.desired'),
    ('robots.robot2.desired.l', 0.0, 'robots.robot2.desired.l'),
    ('robots.robot2.desired.l', -0.1, 'robots.robot2.desired.l'),
    ('robots.robot2.desired.psi', 'half pi', 'robots.robot2.desired.psi'),
    ('robots.robot2.controller', 'pid', 'robots.robot2.controller'),
    ('robots.robot2.gains', {'p1': [8, 8]}, 'robots.robot2.gains.p1'),
    ('robots.robot2.gains', {'K': [-2, 2]}, 'robots.robot2.gains.K'),
    ('robots.robot2.gains', {'p1': [7, 7]}, 'robots.robot2.gains.p1'),
    ('robots.robot2.initial.l', '0.5m', 'robots.robot2.initial.l'),
    ('robots.robot2.initial', DELETE, 'robots.robot2'),
    ('robots.robot2.colour', 'red', 'robots.robot2.colour'),
    ('robots.robot1.trajectory.type', 'spiral', 'robots.robot1.trajectory.type'),
    ('robots.robot1.trajectory.radius', 2.0, 'robots.robot1.trajectory.radius'),
    ('robots.robot1.disturbance.amplitude', [0.5, 0.5], 'robots.robot1.disturbance.amplitude'),
    ('robots.robot1.disturbance.frequency', -1.0, 'robots.robot1.disturbance.frequency'),
    ('robots.robot2.limits', {'a_max': 0}, 'robots.robot2.limits.a_max'),
    ('controllers', {'dit_smc_ndob': {'c': [0, 50]}}, 'controllers.dit_smc_ndob.c'),
    ('controllers', {'lqr': {}}, 'controllers.lqr'),
    ('record', {'topics': ['robot1/odom']}, 'record.topics'),
    ('speed', 3, 'speed'),
]
