"""Fixtures shared by the test layers: child processes of runs and nodes, ROS contexts.

The helpers behind them are in ``support/`` (importable through setup.cfg's ``pythonpath =
test``); each fixture imports its helper when it is used, so that a module without rclpy
is skipped by the helper's importorskip rather than failing the whole session.
"""

import contextlib
import os
import signal
import subprocess
import sys

import pytest


def pytest_configure(config):
    """Give the children the default SIGINT, whatever the suite was started with.

    A shell without job control starts ``cmd &`` with SIGINT ignored, and an ignored signal
    stays ignored across exec, so formation-run and formation-sweep (which, as they should,
    leave an inherited SIG_IGN alone) would not see the tests' Ctrl-C. A handled signal is
    reset to the default at exec: installing Python's own handler here is enough.
    """
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture
def launcher(tmp_path):
    from support.runs import Orchestrator
    started = []

    def start(args, **kwargs):
        orch = Orchestrator(args, tmp_path / 'runs', **kwargs)
        started.append(orch)
        return orch

    yield start
    for orch in started:
        orch.kill()


@pytest.fixture
def nodes(tmp_path):
    """Start node processes with nodes.start(...); all are stopped at teardown."""
    from support.nodes import NodeProcess
    started = []

    class Factory:
        def start(self, module, namespace, params, domain, name=None, extra=()):
            proc = NodeProcess(tmp_path, module, namespace, params, domain,
                               name or f'n{len(started)}', extra)
            started.append(proc)
            return proc

    yield Factory()
    for proc in started:
        try:
            proc.stop()
        except Exception:   # already killed; nothing must be left behind
            pass


@pytest.fixture
def ros_env():
    """Return the DDS environment of the test-side nodes (test/sim_nodes overrides it)."""
    return {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST', 'FASTDDS_BUILTIN_TRANSPORTS': 'UDPv4'}


@pytest.fixture
def ros_factory(monkeypatch, ros_env):
    """Yield make(domain): a test-side support.nodes.Ros on it; all are closed at teardown."""
    from support.nodes import Ros
    for key, value in ros_env.items():
        monkeypatch.setenv(key, value)
    made = []

    def make(domain):
        ros = Ros(domain)
        made.append(ros)
        return ros
    yield make
    for ros in made:
        ros.close()


@pytest.fixture(scope='module')
def lockstep_run(tmp_path_factory, domain_pool):
    """Run the paper scenario with formation-run in lockstep over DDS, 12 s, recorded."""
    out = tmp_path_factory.mktemp('lockstep') / 'runs'
    with domain_pool.lease() as domain:
        return _lockstep_run(out, domain)


def _lockstep_run(out, domain):
    from support.analyze import analyze_env, LOCKSTEP_DURATION
    from support.paths import PAPER, ROOT
    proc = subprocess.Popen(
        [sys.executable, '-m', 'formation_control.cli.run', str(PAPER), '--mode',
         'lockstep', '--duration', str(LOCKSTEP_DURATION), '--domain-id', str(domain), '--quiet',
         '--out', str(out)], cwd=ROOT, env=analyze_env(), text=True, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=300)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        stdout, stderr = proc.communicate()
        pytest.fail(f'formation-run did not finish in 300 s:\n{stdout}\n{stderr}')
    assert proc.returncode == 0, f'{stdout}\n{stderr}'
    (run_dir,) = [p for p in out.iterdir() if p.is_dir()]
    return run_dir


# --- ROS_DOMAIN_IDs: support.domains --------------------------------------------------------

@pytest.fixture(scope='session')
def domain_pool():
    """Return the session's DomainPool (module-scoped fixtures hold an id with ``.lease()``)."""
    from support.domains import DomainPool
    return DomainPool()


@pytest.fixture
def domain_id(domain_pool):
    """Yield a ROS_DOMAIN_ID that no other test session uses, reserved for this test."""
    with domain_pool.lease() as domain:
        yield domain


@pytest.fixture
def domain_ids(domain_pool):
    """Call it for each further ROS_DOMAIN_ID the test needs; all are reserved until its end."""
    with contextlib.ExitStack() as stack:
        yield lambda: stack.enter_context(domain_pool.lease())
