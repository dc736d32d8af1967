"""A recorded run as time-aligned CSV files (formation-analyze export)."""

import csv
import math
from pathlib import Path
from typing import List, Optional, Union

import numpy as np

from formation_control.analysis.loading import as_run, BagLike, ScenarioLike
from formation_control.analysis.runs import align

__all__ = ['export_csv', 'FOLLOWER_COLUMNS', 'ROBOT_COLUMNS']

ROBOT_COLUMNS = ('t', 'stamp_ns', 'log_ns', 'x', 'y', 'theta', 'qz', 'qw', 'v', 'v_lat',
                 'omega', 'a', 'beta')
FOLLOWER_COLUMNS = ('t', 'stamp_ns', 'log_ns', 'l', 'psi', 'l_d', 'psi_d', 'e_l', 'e_psi',
                    's_l', 's_psi', 'dhat_l', 'dhat_psi', 'ed_l', 'ed_psi', 'a', 'beta')


def _cell(value):
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    return repr(float(value)) if math.isfinite(value) else 'nan'


def export_csv(bag: BagLike, out_dir: Union[str, Path], scenario: Optional[ScenarioLike] = None
               ) -> List[Path]:
    """Write ``robot_<name>.csv`` and ``follower_<name>.csv`` into ``out_dir``; return paths.

    Robot files: one row per odometry stamp with the pose, twist and the robot's command at
    that stamp (NaN where it has none), and for a velocity-commanded robot its cmd_vel
    (v_cmd, omega_cmd). Follower files: one row per control stamp with l, ψ,
    their desired values, errors, sliding variables, d̂, the NDOB error d − d̂ and the
    command. Floats are written with repr (they read back exactly).

    Args:
        bag: the bag or the loaded run.
        out_dir: the directory to write (created if needed).
        scenario: the run's scenario, or None (the run's scenario.yaml if found).

    Returns:
        The paths written.
    """
    run = as_run(bag, scenario)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for r, odom in run.robots.items():
        cmd = run.commands.get(r)
        aligned = {}
        for k in ('a', 'beta'):
            src = cmd.fields[k] if cmd is not None else np.zeros(0)
            stamps = cmd.stamps_ns if cmd is not None else np.zeros(0, dtype=np.int64)
            aligned[k] = align(stamps, src.reshape(-1, 1), odom.stamps_ns)[:, 0]
        cols = [odom.t, odom.stamps_ns, odom.log_ns] + \
            [odom.fields[k] for k in ROBOT_COLUMNS[3:11]] + [aligned['a'], aligned['beta']]
        header = ROBOT_COLUMNS
        vel = run.velocity_commands.get(r)
        if vel is not None:       # a velocity-commanded base: its cmd_vel too
            header = ROBOT_COLUMNS + ('v_cmd', 'omega_cmd')
            cols += [align(vel.stamps_ns, vel.fields[k].reshape(-1, 1), odom.stamps_ns)[:, 0]
                     for k in ('v', 'omega')]
        written.append(_write_csv(out_dir / f'robot_{r}.csv', header, cols))
    for f, s in run.followers.items():
        ed = run.disturbance_error.get(f)
        nan = np.full(len(s), np.nan)
        fields = dict(s.fields, ed_l=ed[0] if ed else nan, ed_psi=ed[1] if ed else nan)
        cols = [s.t, s.stamps_ns, s.log_ns] + [fields[k] for k in FOLLOWER_COLUMNS[3:]]
        written.append(_write_csv(out_dir / f'follower_{f}.csv', FOLLOWER_COLUMNS, cols))
    return written


def _write_csv(path, header, columns):
    with open(path, 'w', newline='', encoding='utf-8') as stream:
        writer = csv.writer(stream)
        writer.writerow(header)
        lists = [c.tolist() for c in columns]
        for row in zip(*lists):
            writer.writerow([_cell(v) for v in row])
    return path
