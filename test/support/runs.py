"""formation-run as a child process, its environment and what it leaves behind."""

import copy
import json
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

import pytest

from formation_control.formation import closed_loop
from formation_control.orchestration import host_plan

from support.metrics import assert_metrics_equal
from support.paths import ROOT

rclpy = pytest.importorskip('rclpy', reason='the DDS tests need rclpy')


# UDP only on one machine: FASTDDS_BUILTIN_TRANSPORTS=UDPv4 with the SUBNET discovery range.
# Under LOCALHOST rmw_fastrtps adds shared memory whatever the builtin transports say (see
# orchestrator.discovery_range), and a SIGKILLed process leaves its ports in /dev/shm: its peers
# then stalled 0.3 s (the likely cause, not proven, of a node that once hung at start in CI).
# 4 MiB socket buffers, as across hosts (host_plan.UDP_TRANSPORTS).
UDP_ONLY = {'FASTDDS_BUILTIN_TRANSPORTS': host_plan.UDP_TRANSPORTS,
            'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET'}


def run_env(**extra):
    env = dict(os.environ, PYTHONUNBUFFERED='1', ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    env['PYTHONPATH'] = os.pathsep.join(
        [str(ROOT)] + [p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p])
    env.update(extra)
    return env


def run_processes(out_dir):
    """Return [(pid, argv)] of live processes started for a run under ``out_dir``.

    A run's nodes are the only processes with a ``<out_dir>/<run>/params/...`` argument.
    """
    marker = str(out_dir) + os.sep
    found = []
    for entry in Path('/proc').iterdir():
        if not entry.name.isdigit():
            continue
        try:
            argv = (entry / 'cmdline').read_bytes().split(b'\0')
        except OSError:
            continue
        args = [a.decode(errors='replace') for a in argv if a]
        if any(a.startswith(marker) and '/params/' in a for a in args):
            found.append((int(entry.name), args))
    return found


def assert_nothing_left(out_dir):
    deadline = time.monotonic() + 3.0      # the last exits may still be being reaped
    left = run_processes(out_dir)
    while left and time.monotonic() < deadline:
        time.sleep(0.05)
        left = run_processes(out_dir)
    assert not left, f'processes of the run are still alive: {left}'


def kill_leftovers(out_dir):
    for pid, _ in run_processes(out_dir):
        try:
            os.killpg(pid, signal.SIGKILL)
        except OSError:
            pass


class Orchestrator:
    """formation-run as a child process (own session); killed with its run if a test fails."""

    def __init__(self, args, out_dir, env=None, wrapper=None):
        self.out_dir = Path(out_dir)
        if wrapper is None:
            cmd = [sys.executable, '-m', 'formation_control.cli.run']
        else:
            cmd = [sys.executable, '-c', wrapper]
        cmd += [str(a) for a in args] + ['--out', str(out_dir)]
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env or run_env(), text=True,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     start_new_session=True)

    def wait(self, timeout):
        try:
            out, err = self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            out, err = self.proc.communicate()
            pytest.fail(f'formation-run did not finish within {timeout} s:\n{out}\n{err}')
        return self.proc.returncode, out, err

    def kill(self):
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
        kill_leftovers(self.out_dir)

    def run_dir(self):
        runs = [p for p in self.out_dir.iterdir() if p.is_dir()]
        assert len(runs) == 1, runs
        return runs[0]


class ClockWatch:
    """A test-side rclpy node on the run's domain that follows /clock."""

    def __init__(self, domain_id):
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock
        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node('test_clock_watch', context=self.context)
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.t = 0.0
        self.node.create_subscription(
            Clock, '/clock', self._on_clock,
            QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))

    def _on_clock(self, msg):
        self.t = max(self.t, msg.clock.sec + msg.clock.nanosec * 1e-9)

    def wait_for(self, seconds, timeout, proc):
        deadline = time.monotonic() + timeout
        while self.t < seconds:
            assert proc.poll() is None, 'formation-run ended early'
            assert time.monotonic() < deadline, f'/clock did not reach {seconds} s'
            self.executor.spin_once(timeout_sec=0.1)

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


def pid_of(out_dir, label):
    for pid, args in run_processes(out_dir):
        if any(a.endswith(f'/params/{label}.yaml') for a in args):
            return pid
    raise AssertionError(f'no process of {label}')


def run_and_offline(args, scenario, duration, out_dir):
    """Run formation-run with ``args``; return (its metrics.json metrics, the offline Run)."""
    orch = Orchestrator(args + ['--duration', duration, '--quiet'], out_dir)
    try:
        code, out, err = orch.wait(timeout=400)
    finally:
        orch.kill()
    assert code == 0, f'{out}\n{err}'
    dds = json.loads((orch.run_dir() / 'metrics.json').read_text())['metrics']
    sc = copy.deepcopy(scenario)
    sc.duration = duration
    offline = closed_loop.simulate(sc)
    assert_metrics_equal(dds, offline.metrics())
    assert_nothing_left(out_dir)
    return dds, offline


def assert_completed(code, out, err, collisions_may_happen=False):
    """Assert formation-run completed: exit 0, or exit 3 only for bodies that touched.

    ``collisions_may_happen``: the test injects a fault that can bring two robots together (a
    killed follower, a cut link); the unsafe-run verdict then rightly says so (exit 3, one
    ``UNSAFE: ... collided`` line per pair), and nothing else may be wrong.
    """
    if collisions_may_happen and code == 3:
        unsafe = [line for line in (out + err).splitlines() if line.startswith('UNSAFE: ')]
        assert unsafe and all('collided' in line for line in unsafe), f'{out}\n{err}'
        return
    assert code == 0, f'exit code {code}\n{out}\n{err}'
