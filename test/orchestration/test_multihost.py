"""The formation across hosts: network namespaces, UDP-only DDS, discovery, link partitions.

* Scenario keys ``hosts:``, ``network:`` and ``host:`` are validated with the key in the error
  (and formation-run refuses such a file with exit code 2 before anything starts); the host
  plan gives each process the DDS environment of its discovery mode.
* The namespaces themselves: unicast crosses the bridge, nothing does once a host's link is
  down, multicast does not cross a bridge made without it, and nothing is left afterwards.
* config/scenarios/paper_circle_hosts.yaml (simulator, leader and recorder on host ``base``,
  each follower on its own host) in lockstep, with multicast discovery and with the discovery
  server, and paper_circle.yaml on one host: all three reproduce the offline closed loop
  exactly (metrics and final states within 1e-9), no lockstep step is missed, no message is
  lost; the real-time factors are printed.
* Realtime, one host against three hosts, the same scenario one after the other: both
  converge (|e_l| < 2 cm, |e_psi| < 0.1 rad over the last 2 s), both hold the control
  period (p50); the test prints the metrics and the loop timing side by side
  (doc/hosts.md).
* A partition in realtime: robot2's host loses its link for 2 s; the follower brakes on its
  stale odometry, its commands and formation topics have a gap in the bag, it rejoins when the
  link is back and the formation re-converges; the orchestrator's summary reports all that.
* No namespace and no process is left, also when a node fails or formation-run is SIGKILLed.

The DDS tests need root (``ip netns``); each has its own ROS_DOMAIN_ID (the domain_id
fixture) and is bounded in time.
"""

import json
import math
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

from formation_control.formation import closed_loop
from formation_control.orchestration import host_plan, hosts
from formation_control.formation.scenario import load_scenario, parse_scenario, ScenarioError

from support.metrics import assert_metrics_equal
from support.runs import assert_completed, Orchestrator, run_env


ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / 'config' / 'scenarios' / 'paper_circle.yaml'
HOSTS = ROOT / 'config' / 'scenarios' / 'paper_circle_hosts.yaml'
REALTIME_DURATION = 10.0

_NETNS = None


def _netns():
    global _NETNS
    if _NETNS is None:
        _NETNS = hosts.netns_support() if os.geteuid() == 0 else (False, 'not root')
    return _NETNS


needs_netns = pytest.mark.skipif('not _netns()[0]', reason='network namespaces unavailable')


# --- scenario keys (pure) ---------------------------------------------------------------------

@pytest.fixture(scope='module')
def hosts_data():
    return yaml.safe_load(HOSTS.read_text())


def test_hosts_scenario_reads_as_written(hosts_data):
    sc = load_scenario(HOSTS)
    assert sc.hosts == {'base': '10.201.0.1', 'pc2': '10.201.0.2', 'pc3': '10.201.0.3'}
    assert {n: r.host for n, r in sc.robots.items()} == {
        'robot1': 'base', 'robot2': 'pc2', 'robot3': 'pc3'}
    assert sc.network['simulator'] == sc.network['recorder'] == 'base'
    assert sc.network['discovery'] == 'multicast' and sc.network['partitions'] == []
    # apart from the hosts it is the paper scenario: same robots, gains, disturbances
    paper = load_scenario(PAPER)
    for name in paper.robots:
        assert sc.robots[name].pose == paper.robots[name].pose
    assert sc.gains_for('robot2') == paper.gains_for('robot2')
    # addresses left out are the subnet's first free ones, in order
    data = dict(hosts_data, hosts={'base': {'address': '10.201.0.2'}, 'pc2': {}, 'pc3': None})
    assert parse_scenario(data).hosts == {'base': '10.201.0.2', 'pc2': '10.201.0.1',
                                          'pc3': '10.201.0.3'}


def _with(data, change):
    data = json.loads(json.dumps(data))
    change(data)
    return data


BAD_HOSTS = [
    (lambda d: d['robots']['robot2'].update(host='pc9'), 'robots.robot2.host', 'unknown host'),
    (lambda d: d['robots']['robot2'].pop('host'), 'robots.robot2.host', 'missing'),
    (lambda d: d['robots']['robot3'].update(host='local'), 'robots.robot3.host',
     "'local' is not a host"),
    (lambda d: d['hosts'].update({'pc-4': {}}), 'hosts.pc-4', 'identifiers'),
    (lambda d: d['hosts'].update({'local': {}}), 'hosts.local', 'this machine'),
    (lambda d: d['hosts']['pc2'].update(address='10.202.0.2'), 'hosts.pc2.address',
     'not a host address of network.subnet'),
    (lambda d: d['hosts']['pc2'].update(address='10.201.0.255'), 'hosts.pc2.address',
     'not a host address'),
    (lambda d: d['hosts']['pc2'].update(address='10.201.0.1'), 'hosts.pc2.address', 'taken'),
    (lambda d: d['hosts']['pc2'].update(address='10.201.0.300'), 'hosts.pc2.address',
     'not an IPv4 address'),
    (lambda d: d['hosts']['pc2'].update(port=5), 'hosts.pc2.port', ''),
    (lambda d: d['network'].update(subnet='10.201.0.0/30'), 'network.subnet', '16..29'),
    (lambda d: d['network'].update(subnet='fe80::/64'), 'network.subnet', 'not an IPv4'),
    (lambda d: d['network'].update(discovery='broadcast'), 'network.discovery',
     'multicast, peers, server'),
    (lambda d: d['network'].update(simulator='pc9'), 'network.simulator', 'unknown host'),
    (lambda d: d['network'].update(recorder='local'), 'network.recorder', 'unknown host'),
    (lambda d: d['network'].update(discovery_server='pc9'), 'network.discovery_server',
     'unknown host'),
    (lambda d: d['network'].update(multicast='no'), 'network.multicast', 'true or false'),
    (lambda d: d['network'].update(multicast=False), 'network.multicast', 'peers or server'),
    (lambda d: d['network'].update(partitions={'host': 'pc2'}), 'network.partitions',
     'list'),
    (lambda d: d['network'].update(partitions=[{'host': 'pc9', 'at': 1, 'duration': 1}]),
     'network.partitions[0].host', 'unknown host'),
    (lambda d: d['network'].update(partitions=[{'host': 'pc2', 'at': 1}]),
     'network.partitions[0].duration', 'missing'),
    (lambda d: d['network'].update(partitions=[{'host': 'pc2', 'at': -1, 'duration': 1}]),
     'network.partitions[0].at', ''),
    (lambda d: d['network'].update(partitions=[{'host': 'pc2', 'at': 1, 'duration': 0}]),
     'network.partitions[0].duration', ''),
    (lambda d: d['network'].update(subnets='x'), 'network.subnets', ''),
    (lambda d: [d.pop('hosts')] + [r.pop('host') for r in d['robots'].values()], 'network',
     'needs hosts'),
]


@pytest.mark.parametrize('change, key, words', BAD_HOSTS, ids=[b[1] for b in BAD_HOSTS])
def test_bad_hosts_keys_name_the_key(hosts_data, change, key, words):
    with pytest.raises(ScenarioError) as info:
        parse_scenario(_with(hosts_data, change))
    assert info.value.key == key, str(info.value)
    assert words in info.value.reason, str(info.value)


def test_formation_run_refuses_a_bad_hosts_file(tmp_path, domain_id):
    bad = tmp_path / 'bad.yaml'
    bad.write_text(HOSTS.read_text().replace('pc3: {address: 10.201.0.3}',
                                             'pc3: {address: 10.9.0.3}'))
    done = subprocess.run([sys.executable, '-m', 'formation_control.cli.run', str(bad),
                           '--out', str(tmp_path / 'runs'), '--domain-id', str(domain_id)],
                          cwd=ROOT, env=run_env(), capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stderr
    assert 'hosts.pc3.address' in done.stderr and 'Traceback' not in done.stderr
    assert not (tmp_path / 'runs').exists()          # nothing started, no run directory


def test_host_plan_environment(hosts_data):
    sc = load_scenario(HOSTS)
    env = {'ROS_DOMAIN_ID': '7', 'FASTRTPS_DEFAULT_PROFILES_FILE': '/x/fastdds.xml',
           'ROS_STATIC_PEERS': 'stale', 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    plan = host_plan.HostPlan(sc)
    got = plan.environment(env, 'follower')
    assert got['FASTDDS_BUILTIN_TRANSPORTS'].startswith('UDPv4')   # no shared memory
    assert got['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'SUBNET'
    assert 'FASTRTPS_DEFAULT_PROFILES_FILE' not in got and 'ROS_STATIC_PEERS' not in got
    assert 'ROS_DISCOVERY_SERVER' not in got and got['ROS_DOMAIN_ID'] == '7'
    assert plan.multicast is True and plan.server is None
    peers = host_plan.HostPlan(parse_scenario(_with(
        hosts_data, lambda d: d['network'].update(discovery='peers'))))
    assert peers.environment(env, 'sim')['ROS_STATIC_PEERS'] == \
        '10.201.0.1;10.201.0.2;10.201.0.3'
    assert peers.multicast is False
    server = host_plan.HostPlan(sc, discovery_server=True)
    assert server.server == ('base', '10.201.0.1', host_plan.SERVER_PORT)
    for role, super_client in (('follower', False), ('sim', False), ('recorder', True),
                               ('monitor', True)):
        got = server.environment(env, role)
        assert got['ROS_DISCOVERY_SERVER'] == f'10.201.0.1:{host_plan.SERVER_PORT}'
        assert ('ROS_SUPER_CLIENT' in got) is super_client, role
    assert server.multicast is False
    local = host_plan.HostPlan(load_scenario(PAPER), discovery_server=True, domain_id=33)
    assert local.server == ('local', '127.0.0.1', host_plan.LOCAL_SERVER_PORT_BASE + 33)
    assert 'FASTDDS_BUILTIN_TRANSPORTS' not in local.environment(env, 'sim')
    assert not host_plan.HostPlan(load_scenario(PAPER)).active


# --- the namespaces -----------------------------------------------------------------------------

_UDP_RECEIVER = """
import socket, struct, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
s.bind(('', 7399))
s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
             struct.pack('4s4s', socket.inet_aton('239.255.0.1'), socket.inet_aton(sys.argv[1])))
s.settimeout(float(sys.argv[2]))
print('ready', flush=True)
got = set()
try:
    while True:
        got.add(s.recvfrom(100)[0].decode())
except socket.timeout:
    pass
print(' '.join(sorted(got)))
"""
_UDP_SENDER = """
import socket, sys, time
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(sys.argv[1]))
for _ in range(10):
    for word, to in (('unicast', sys.argv[2]), ('multicast', '239.255.0.1')):
        try:
            s.sendto(word.encode(), (to, 7399))
        except OSError:
            pass
    time.sleep(0.03)
"""


def _exchange(net, sender, receiver):
    """Send unicast and multicast from ``sender`` to ``receiver``; return what arrived."""
    to = net.hosts[receiver]
    listen = subprocess.Popen(net.exec_prefix(receiver) + [sys.executable, '-c', _UDP_RECEIVER,
                                                           to, '1.0'],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert listen.stdout.readline().strip() == 'ready'     # bound and joined
        net.run(sender, [sys.executable, '-c', _UDP_SENDER, net.hosts[sender], to],
                timeout=20, check=True)
        out, _ = listen.communicate(timeout=20)
    finally:
        if listen.poll() is None:
            listen.kill()
            listen.wait()
    return set(out.split())


@needs_netns
@pytest.mark.parametrize('multicast', [True, False])
def test_network_links_and_teardown(multicast):
    links_before = subprocess.run([hosts.ip_command(), '-o', 'link'], capture_output=True,
                                  text=True, check=True).stdout
    prefix = f'fc{os.getpid()}t{int(multicast)}-'
    net = hosts.Network({'base': '10.201.0.1', 'pc2': '10.201.0.2'}, '10.201.0.0/24',
                        multicast=multicast, prefix=prefix)
    try:
        net.create()
        assert sorted(hosts.namespaces(prefix)) == sorted(
            [prefix + 'switch', prefix + 'base', prefix + 'pc2'])
        want = {'unicast', 'multicast'} if multicast else {'unicast'}
        assert _exchange(net, 'pc2', 'base') == want
        net.set_link('pc2', False)
        assert _exchange(net, 'pc2', 'base') == set()        # the link is down: nothing
        net.set_link('pc2', True)
        assert _exchange(net, 'pc2', 'base') == want
        assert [e['up'] for e in net.events] == [False, True]
    finally:
        net.teardown()
    assert hosts.namespaces(prefix) == []
    # nothing was added to this machine's own network
    after = subprocess.run([hosts.ip_command(), '-o', 'link'], capture_output=True, text=True,
                           check=True).stdout
    assert len(after.splitlines()) == len(links_before.splitlines())


# --- runs over DDS ------------------------------------------------------------------------------

def _run_processes(out_dir):
    """Return [(pid, argv)] of live processes of runs under ``out_dir`` (nodes, server)."""
    marker = str(out_dir) + os.sep
    found = []
    for entry in Path('/proc').iterdir():
        if not entry.name.isdigit():
            continue
        try:
            argv = [a.decode(errors='replace')
                    for a in (entry / 'cmdline').read_bytes().split(b'\0') if a]
            cwd = os.readlink(entry / 'cwd')
        except OSError:
            continue
        if any(a.startswith(marker) for a in argv) or (cwd + os.sep).startswith(marker):
            found.append((int(entry.name), argv))
    return found


def _reapers(prefix):
    found = []
    for entry in Path('/proc').iterdir():
        try:
            argv = (entry / 'cmdline').read_bytes().split(b'\0')
        except OSError:
            continue
        if b'formation_control.orchestration.hosts' in argv and prefix.encode() in argv:
            found.append(int(entry.name))
    return found


def assert_nothing_left(out_dir, pid, timeout=3.0):
    """No namespace fc<pid>-*, no process of the run, no reaper (within ``timeout`` s)."""
    prefix = f'{hosts.PREFIX}{pid}-'
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and (hosts.namespaces(prefix) or _run_processes(out_dir)
                                           or _reapers(prefix)):
        time.sleep(0.1)
    assert hosts.namespaces(prefix) == [], 'namespaces left'
    assert _run_processes(out_dir) == [], 'processes left'
    assert _reapers(prefix) == [], 'reaper left'


class Run(Orchestrator):
    """formation-run as a child process; killed (with its namespaces) when a test fails."""

    def __init__(self, args, out_dir, wrapper=None):
        super().__init__(args, out_dir, env=run_env(), wrapper=wrapper)
        self.started = time.monotonic()

    def wait(self, timeout):
        result = super().wait(timeout)
        self.wall = time.monotonic() - self.started
        return result

    def kill(self):
        super().kill()
        self.proc.wait()
        for pid, _ in _run_processes(self.out_dir):   # the discovery server too
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
        hosts.sweep(f'{hosts.PREFIX}{self.proc.pid}-')


@pytest.fixture
def launcher(tmp_path):
    started = []

    def start(args, **kwargs):
        run = Run(args, tmp_path / f'runs{len(started)}', **kwargs)
        started.append(run)
        return run
    yield start
    for run in started:
        run.kill()


def _finish(run, timeout, collisions_may_happen=False):
    code, out, err = run.wait(timeout)
    assert_completed(code, out, err, collisions_may_happen)
    assert_nothing_left(run.out_dir, run.proc.pid)
    run_dir = run.run_dir()
    return run_dir, out, json.loads((run_dir / 'metrics.json').read_text())


@pytest.fixture(scope='module')
def offline():
    return closed_loop.simulate(load_scenario(PAPER))


@needs_netns
@pytest.mark.parametrize('discovery', ['local', 'multicast', 'server'])
def test_lockstep_on_hosts_reproduces_the_offline_loop(launcher, offline, discovery, domain_id):
    """One host (the reference), three hosts with multicast, three with the discovery server."""
    domain = domain_id
    from formation_control.analysis import runs as run_analysis
    args = [PAPER if discovery == 'local' else HOSTS, '--mode', 'lockstep', '--domain-id',
            domain, '--quiet']
    if discovery == 'server':
        args.append('--discovery-server')
    run = launcher(args)
    run_dir, out, result = _finish(run, timeout=300)
    worst = assert_metrics_equal(result['metrics'], offline.metrics())
    steps = offline.scenario.steps
    print(f'\nlockstep, {discovery}: real-time factor {result["real_time_factor"]:.2f} '
          f'({result["wall_time_stepping"] / steps * 1e3:.2f} ms of wall time per step), '
          f'largest metric difference against offline {worst!r}')
    assert result['missed_steps'] == 0 and result['problems'] == []
    bag_run = run_analysis.load_run(run_dir / 'bag')
    sc = offline.scenario
    for name in sc.robots:                   # the final states, as the offline loop's
        want = closed_loop.measure(offline.states[name][-1])
        got = bag_run.final_measurement(name)
        for key in ('x', 'y', 'theta', 'v', 'omega'):
            assert abs(getattr(got, key) - getattr(want, key)) <= 1e-9, (name, key)
    for f, series in bag_run.followers.items():
        assert len(series) == sc.steps, f            # every step reached the recorder
    if discovery == 'local':
        assert 'network' not in result
        return
    net = result['network']
    assert net['discovery'] == discovery and net['multicast'] is (discovery == 'multicast')
    assert net['hosts']['pc2']['nodes'] == ['robot2_follower_controller']
    assert net['hosts']['pc3']['nodes'] == ['robot3_follower_controller']
    base = set(net['hosts']['base']['nodes'])
    assert {'unicycle_sim', 'robot1_leader_trajectory', 'recorder'} <= base
    assert ('discovery_server' in base) is (discovery == 'server')
    assert 'network: 3 hosts (network namespaces) on 10.201.0.0/24, UDPv4 only' in out
    # every process ran in its host's namespace, over UDP only
    log = (run_dir / 'logs' / 'robot2_follower_controller.log').read_text()
    assert f'netns exec {net["hosts"]["pc2"]["namespace"]} ' in log.splitlines()[0]
    script = (run_dir / 'hosts' / 'pc2.sh').read_text()
    assert 'FASTDDS_BUILTIN_TRANSPORTS=' in script and 'follower_controller' in script
    assert f'ROS_DOMAIN_ID={domain}' in script
    if discovery == 'server':
        assert f'ROS_DISCOVERY_SERVER=10.201.0.1:{host_plan.SERVER_PORT}' in script
        server_log = (run_dir / 'logs' / 'discovery_server.log').read_text()
        assert 'Server is running' in server_log and '10.201.0.1' in server_log
    assert not (run_dir / 'fastdds.xml').exists()    # no shared-memory profile


def _timing_table(rows):
    lines = ['| | ' + ' | '.join(name for name, _ in rows) + ' |',
             '|---|' + '---|' * len(rows)]
    keys = [('settling 2 % robot2 / robot3 (s)', 'settling_time_2pct', 1, '{:.2f}'),
            ('RMS e_l robot2 / robot3 (mm)', 'rms_l', 1e3, '{:.3f}'),
            ('RMS e_ψ robot2 / robot3 (mrad)', 'rms_psi', 1e3, '{:.3f}')]
    for label, key, scale, fmt in keys:
        cells = []
        for _, res in rows:
            cells.append(' / '.join(fmt.format(res['metrics'][f][key] * scale)
                                    for f in ('robot2', 'robot3')))
        lines.append(f'| {label} | ' + ' | '.join(cells) + ' |')
    for label, key in (('cmd period p50 / p99 (ms)', 'period'),
                       ('odometry→command latency p50 / p99 (ms)', 'latency')):
        for robot in ('robot1', 'robot2', 'robot3'):
            cells = []
            for _, res in rows:
                t = res['loop_timing'][robot]
                cells.append(f'{t[key + "_p50"] * 1e3:.1f} / {t[key + "_p99"] * 1e3:.1f}')
            lines.append(f'| {robot} {label} | ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines)


@needs_netns
def test_realtime_one_host_against_three_hosts(launcher, offline):
    """The same scenario in realtime, on one host and on three; both converge and keep time."""
    from formation_control.analysis import runs as run_analysis
    rows = []
    for name, scenario, domain in (('1 host', PAPER, 152), ('3 hosts', HOSTS, 153)):
        run = launcher([scenario, '--mode', 'realtime', '--duration', REALTIME_DURATION,
                        '--domain-id', domain, '--quiet'])
        run_dir, out, result = _finish(run, timeout=120)
        assert 'loop timing (realtime):' in out
        rows.append((name, result))
    print('\n' + _timing_table(rows))
    period = offline.scenario.control_period
    for name, result in rows:
        run_data = run_analysis.load_run(Path(result['bag']))
        for f, series in run_data.followers.items():
            # converged by the end: under load a pause of a node (held command, sign-law
            # chattering) kicks the errors by centimetres, and they settle again within about
            # a second
            late = series.t >= series.t[-1] - 1.0
            assert np.nanmax(np.abs(series.e_l[late])) < 0.02, (name, f)
            assert np.nanmax(np.abs(series.e_psi[late])) < 0.1, (name, f)
        sim_steps = len(run_data.robots['robot1'].t)
        for robot, timing in result['loop_timing'].items():
            # a command per follower tick; a loaded machine skips timer periods (845 of 1000
            # seen at load 8), so the reference is the simulator's timer (same period) in this run
            assert timing['count'] >= 0.7 * sim_steps, (name, robot, sim_steps)
            assert abs(timing['period_p50'] - period) <= 0.1 * period, (name, robot)
            assert timing['latency_p50'] < 5 * period, (name, robot, timing)


@needs_netns
def test_partition_brakes_rejoins_and_reconverges(launcher, tmp_path, domain_id):
    from formation_control.analysis import runs as run_analysis
    cut_at, cut_for = 5.0, 2.0
    scenario = tmp_path / 'partition.yaml'
    scenario.write_text(HOSTS.read_text().replace('name: paper_circle_hosts',
                                                  'name: paper_circle_partition')
                        + f'  partitions: [{{host: pc2, at: {cut_at}, duration: {cut_for}}}]\n')
    run = launcher([scenario, '--mode', 'realtime', '--duration', 16.0, '--domain-id', domain_id,
                    '--quiet'])
    # braking on a stale leader while the link is down can bring robot2 against robot1
    run_dir, out, result = _finish(run, timeout=120, collisions_may_happen=True)
    print(out)
    cut = result['network']['partitions'][0]
    assert cut['done'] is True and cut['host'] == 'pc2'
    down, up = cut['down_t'], cut['up_t']
    assert up - down == pytest.approx(cut_for, abs=0.3)
    assert down == pytest.approx(cut_at, abs=1.0)     # run time counts from the first odometry
    eff = cut['effects']['robot2']
    assert down - 0.1 <= eff['gap_start'] <= down and up <= eff['gap_end'] <= up + 0.5, eff
    assert eff['reconverged_after'] is not None and eff['reconverged_after'] < 8.0, eff
    for other, gap in cut['effects'].items():      # robot3's link stayed up: at most a pause
        assert other == 'robot2' or gap['gap'] < 0.5, (other, gap)
    assert f'partition: link of pc2 down at t = {down:.2f} s' in out
    assert 'robot2: no controller step for' in out and 're-converged' in out

    run_data = run_analysis.load_run(run_dir / 'bag')
    r2, r3 = run_data.followers['robot2'], run_data.followers['robot3']
    inside = (r2.t > down + 0.1) & (r2.t < up - 0.1)
    assert not inside.any()                             # the bag holds the gap ...
    assert np.diff(r3.t[(r3.t > down) & (r3.t < up)]).max() < 0.5   # ... robot3 has none
    # Braking while stale: 0.5 s (odom_timeout) after the last odometry, for 0.5 s (1/k), a =
    # -2 v and beta = -2 omega of the last odometry, then one zero command. Sent while cut
    # off, they reached the recorder only after the link came back (reliable, kept).
    last_step = r2.stamps_ns[r2.t <= down].max()
    own = run_data.robots['robot2']
    k = int(np.flatnonzero(own.stamps_ns == last_step)[0])
    v, omega = own.v[k], own.omega[k]
    cmds = run_data.commands['robot2']
    # the report counts the commands inside the gap of controller steps that are no step
    in_gap = (cmds.t > eff['gap_start']) & (cmds.t < eff['gap_end']) \
        & ~np.isin(cmds.stamps_ns, r2.stamps_ns)
    assert in_gap.sum() == eff['braking_commands'], (in_gap.sum(), eff)
    # the stale-odometry braking while the link was down
    sel = (cmds.stamps_ns > last_step) & (cmds.t < up)
    a, beta = cmds.a[sel], cmds.beta[sel]
    waited = (cmds.stamps_ns[sel] - last_step) / 1e9
    arrived = (cmds.log_ns[sel] - run_data.origin_ns) / 1e9
    assert 40 <= sel.sum() <= 60 and sel.sum() <= in_gap.sum(), sel.sum()
    assert waited.min() >= 0.45 and waited.max() <= 1.05, waited
    assert np.allclose(a[:-1], -2 * v) and np.allclose(beta[:-1], -2 * omega), (a, v)
    assert a[-1] == 0.0 and beta[-1] == 0.0
    assert arrived.min() >= up - 0.05, arrived            # delivered after the link was back
    # The simulator (on base) held robot2 without commands and braked it (cmd_timeout): from
    # cmd_timeout = 0.5 s on, v' = -2 v + pi.e(theta). The speed falls as e^(-2 t) (to e^-2.6
    # by the window before the link is back) down to the disturbance's floor: pi of amplitude
    # 0.2 per axis at 0.5 Hz gives |v| <= 0.2 sqrt(2) / |2 + j pi| = 0.076 m/s (x1.5 for the
    # slip and the mass fluctuation). Holding the last command instead would keep ~speed_before.
    speed_before = np.abs(own.v[(own.t > down - 1.0) & (own.t < down)]).mean()
    speed_at_up = np.abs(own.v[(own.t > up - 0.2) & (own.t < up)]).max()
    floor = 0.2 * math.sqrt(2) / abs(complex(2.0, 2 * math.pi * 0.5))
    assert speed_before > 0.2, speed_before
    assert speed_at_up < speed_before * math.exp(-2.6) + 1.5 * floor, (speed_before, speed_at_up)
    # after the link is back: re-converged to the band it held before the cut
    for series in (r2, r3):
        tail = series.t >= series.t[-1] - 2.0
        # the band of the 1.5 s before the cut (settled: 2 % at 3.5 s) is this run's floor of
        # jitter and disturbance; 20 mm where that floor is low
        before = (series.t >= down - 1.5) & (series.t < down)
        band = max(0.02, 1.5 * np.nanmax(np.abs(series.e_l[before])))
        assert np.nanmax(np.abs(series.e_l[tail])) < band, band
        assert np.nanmax(np.abs(series.e_psi[tail])) < 0.1


_WRAPPER = """
import sys
from formation_control.formation import node_params
from formation_control.orchestration import orchestrator
_follower_params = node_params.follower_params
def follower_params(scenario, name, mode):
    params = _follower_params(scenario, name, mode)
    if name == 'robot3':
        params['gains.K'] = [-1.0, -1.0]    # the scenario's validation is bypassed
    return params
node_params.follower_params = follower_params
sys.argv[0] = 'formation-run'
sys.exit(orchestrator.main(sys.argv[1:]))
"""


@needs_netns
def test_failing_node_leaves_no_namespace(launcher, domain_id):
    run = launcher([HOSTS, '--domain-id', domain_id, '--quiet', '--discovery-server'],
                   wrapper=_WRAPPER)
    code, out, err = run.wait(timeout=90)
    assert code == 1, f'{out}\n{err}'
    assert 'node robot3_follower_controller' in err and 'gains.K' in err, err
    assert_nothing_left(run.out_dir, run.proc.pid)


@needs_netns
def test_killed_orchestrator_leaves_no_namespace(launcher, domain_id):
    """SIGKILL on formation-run: PDEATHSIG stops the nodes, the reaper deletes the hosts."""
    run = launcher([HOSTS, '--domain-id', domain_id, '--quiet', '--discovery-server'])
    prefix = f'{hosts.PREFIX}{run.proc.pid}-'
    deadline = time.monotonic() + 90
    sim_log = None
    while True:
        assert run.proc.poll() is None, run.proc.communicate()
        assert time.monotonic() < deadline, 'the run did not start stepping'
        logs = list(run.out_dir.glob('*/logs/unicycle_sim.log'))
        sim_log = logs[0] if logs else None
        if sim_log is not None and ']: starting' in sim_log.read_text():
            break
        time.sleep(0.1)
    assert len(hosts.namespaces(prefix)) == 4 and len(_reapers(prefix)) == 1
    os.kill(run.proc.pid, signal.SIGKILL)
    run.proc.wait(timeout=10)
    assert_nothing_left(run.out_dir, run.proc.pid, timeout=hosts.REAPER_GRACE + 15.0)


def test_discovery_server_on_one_host(launcher, domain_id):
    """``--discovery-server`` without hosts: the server on 127.0.0.1, every node its client."""
    run = launcher([PAPER, '--duration', 2.0, '--discovery-server', '--domain-id', domain_id,
                    '--quiet'])
    run_dir, out, result = _finish(run, timeout=120)
    port = host_plan.LOCAL_SERVER_PORT_BASE + domain_id
    assert result['missed_steps'] == 0 and result['problems'] == []
    assert result['network']['discovery'] == 'server'
    assert f'network: discovery server on 127.0.0.1:{port} (local run)' in out
    assert '  local: discovery_server, unicycle_sim,' in out
    lines = (run_dir / 'hosts' / 'local.sh').read_text().splitlines()
    server = next(line for line in lines if 'fast-discovery-server' in line)
    assert 'ROS_DISCOVERY_SERVER' not in server and 'ROS_SUPER_CLIENT' not in server
    nodes = [line for line in lines if ' -m formation_control.' in line
             or ' -m sim_nodes.' in line]
    assert len(nodes) == 5
    for line in nodes:
        assert f'ROS_DISCOVERY_SERVER=127.0.0.1:{port}' in line, line
        assert ('ROS_SUPER_CLIENT=TRUE' in line) is ('recorder' in line), line
    assert 'Server is running' in (run_dir / 'logs' / 'discovery_server.log').read_text()


@needs_netns
def test_static_peers_without_multicast(launcher, tmp_path, domain_id):
    """``discovery: peers``: ROS_STATIC_PEERS finds the hosts; the bridge passes no multicast."""
    scenario = tmp_path / 'peers.yaml'
    scenario.write_text(HOSTS.read_text().replace('  discovery: multicast',
                                                  '  discovery: peers'))
    run = launcher([scenario, '--duration', 3.0, '--domain-id', domain_id, '--quiet'])
    run_dir, out, result = _finish(run, timeout=120)
    assert result['missed_steps'] == 0 and result['problems'] == []
    assert result['samples'] == {'robot2': 300, 'robot3': 300}
    net = result['network']
    assert net['discovery'] == 'peers' and net['multicast'] is False
    assert 'static peers, no multicast on the bridge' in out
    for host in ('base', 'pc2', 'pc3'):
        script = (run_dir / 'hosts' / f'{host}.sh').read_text()
        assert "ROS_STATIC_PEERS='10.201.0.1;10.201.0.2;10.201.0.3'" in script, host


_NO_IP = """
import sys
from formation_control.orchestration import orchestrator
from formation_control.orchestration import host_plan, hosts
hosts.ip_command = lambda: '/bin/false'          # every ip command fails
sys.argv[0] = 'formation-run'
sys.exit(orchestrator.main(sys.argv[1:]))
"""


def test_hosts_that_cannot_be_made_fail_cleanly(launcher, domain_id):
    run = launcher([HOSTS, '--domain-id', domain_id, '--quiet'], wrapper=_NO_IP)
    code, out, err = run.wait(timeout=60)
    assert code == 1, f'{out}\n{err}'
    assert err.startswith('formation-run: error: cannot set up the hosts: /bin/false netns add')
    assert 'Traceback' not in err
    assert_nothing_left(run.out_dir, run.proc.pid, timeout=10.0)   # the reaper stopped too
