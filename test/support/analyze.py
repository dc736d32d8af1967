"""formation-analyze as a child process."""

import os
import subprocess
import sys

from support.paths import ROOT

LOCKSTEP_DURATION = 12.0


def analyze_env():
    env = dict(os.environ, PYTHONUNBUFFERED='1', ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    env['PYTHONPATH'] = os.pathsep.join(
        [str(ROOT)] + [p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p])
    return env


def cli(*args, timeout=180):
    """Run formation-analyze; return (exit code, stdout, stderr); never a traceback."""
    proc = subprocess.run([sys.executable, '-m', 'formation_control.cli.analyze',
                           *[str(a) for a in args]], cwd=ROOT, env=analyze_env(), text=True,
                          capture_output=True, timeout=timeout)
    assert 'Traceback' not in proc.stderr, proc.stderr
    return proc.returncode, proc.stdout, proc.stderr
