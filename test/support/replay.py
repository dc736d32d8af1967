"""formation-replay into the recorder, both child processes (SCHED_FIFO where allowed)."""

import os
import signal
import subprocess
import sys
import time

from formation_control.bag import open_bag

from support.paths import ROOT

OWN_TOPICS = {'/rosout', '/parameter_events'}   # the nodes' own, not the bag's
RT_PRIORITY = 10


def _rt_allowed():
    try:
        current = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(RT_PRIORITY))
        os.sched_setscheduler(0, current[0], current[1])
        return True
    except (OSError, AttributeError):
        return False


RT = _rt_allowed()


def replay_env(domain):
    env = dict(os.environ, PYTHONUNBUFFERED='1', ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               ROS_DOMAIN_ID=str(domain))
    env['PYTHONPATH'] = os.pathsep.join(
        [str(ROOT)] + [p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p])
    return env


def _fifo():
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(RT_PRIORITY))


def replay_cmd(*args):
    return [sys.executable, '-m', 'formation_control.cli.replay', *[str(a) for a in args]]


def messages(bag):
    with open_bag(bag) as reader:
        return [(m.topic, m.log_time_ns, bytes(m.data)) for m in reader.messages()]


def record_replay(bag, out, domain, *replay_args):
    """Start the recorder, replay ``bag`` into it, stop it; return (replay result, messages)."""
    env = replay_env(domain)
    recorder = subprocess.Popen(
        [sys.executable, '-m', 'formation_control.nodes.recorder', '--ros-args', '-p',
         f'output:={out}', '-p', 'discovery_period:=0.1', '-p', 'compression:=none', '-p',
         'flush_period:=60.0'], cwd=ROOT, env=env, text=True, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, start_new_session=True, preexec_fn=_fifo if RT else None)
    try:
        args = ['--wait-for-subscribers', 30, '--delay', 0.5] + list(replay_args)
        if RT:
            args += ['--rt-priority', RT_PRIORITY]
        result = subprocess.run(replay_cmd(bag, *args), cwd=ROOT, env=env, text=True,
                                capture_output=True, timeout=120)
        time.sleep(0.3)
        os.killpg(recorder.pid, signal.SIGINT)
        log, _ = recorder.communicate(timeout=30)
    finally:
        if recorder.poll() is None:
            os.killpg(recorder.pid, signal.SIGKILL)
            recorder.communicate()
    assert recorder.returncode == 0, log
    assert 'Traceback' not in result.stderr, result.stderr
    assert result.returncode == 0, result.stderr
    assert 'no subscriber after' not in result.stderr, result.stderr
    return result, [m for m in messages(out) if m[0] not in OWN_TOPICS]
