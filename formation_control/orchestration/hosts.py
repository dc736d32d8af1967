"""Hosts: a formation's nodes on separate network stacks, talking DDS over UDP.

On real robots every robot is its own computer. For tests and demos, formation-run makes the
hosts a scenario names (``hosts:``, ``network:``, ``host:`` per robot; see
formation_control.formation.scenario) out of Linux network namespaces it creates itself::

    namespace fc<pid>-switch       bridge br0, one port p<i> per host (no address at all)
    namespace fc<pid>-<host>       lo, eth0 = <address>/<prefix>, the other end of p<i>

Every address lives inside those namespaces: nothing is added to, or sent to, the machine's
own network. Each node runs as ``ip netns exec fc<pid>-<host> python -m ...``; the
orchestrator's own node (graph checks, the start call, progress) joins the simulator's host
(``setns`` of its main thread). Between namespaces Fast DDS must use UDPv4 only
(``FASTDDS_BUILTIN_TRANSPORTS=UDPv4?sockets_size=4194304``: with shared memory, processes on
one kernel would bypass the links; 4 MiB socket buffers, see host_plan.UDP_TRANSPORTS) and
``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` (LOCALHOST would keep discovery on ``lo``); the run's
``fastdds_hosts.xml`` (HOSTS_PROFILE) shortens the reliable writers' heartbeat to 100 ms.
Discovery is one of

* ``multicast`` — SPDP multicast on the bridge (the default);
* ``peers`` — ``ROS_STATIC_PEERS`` = every host's address, the bridge forwards no multicast;
* ``server`` — ``fast-discovery-server`` on one host (``network.discovery_server``) and
  ``ROS_DISCOVERY_SERVER=<address>:11811`` on every node; the recorder and the orchestrator,
  which need the whole graph, are super clients (``ROS_SUPER_CLIENT=TRUE``). The bridge
  forwards no multicast (its ports have ``mcast_flood off`` and there is no IGMP querier), so
  the run shows that nothing needs it. ``formation-run --discovery-server`` selects it.

Without ``hosts:`` everything stays local, as before; ``--discovery-server`` then runs the
server on 127.0.0.1 (port 5100 + domain id).

Link faults: ``network.partitions`` cuts a host's link (its bridge port down) ``at`` seconds
after the start call for ``duration`` seconds; what that does to the run (gaps, braking,
re-convergence) and every realtime run's loop timing are reported by
formation_control.orchestration.host_report.

Teardown always runs: formation-run calls ``teardown`` in a ``finally`` (also after Ctrl-C or
SIGTERM); a reaper process (``python -m formation_control.orchestration.hosts reap
fc<pid>-``) that waits on a pipe from the orchestrator deletes the namespaces (and any process
left in them) if the orchestrator itself is killed.
"""

import ctypes
import ipaddress
import os
from pathlib import Path
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from typing import Any, Iterable, List, Mapping, Optional, Sequence, Tuple

from formation_control import SOURCE_ROOT
from formation_control.orchestration.host_plan import HostError, HostPlan, \
    PROFILE_VARIABLES, SERVER_LABEL

PREFIX = 'fc'
SWITCH = 'switch'
BRIDGE = 'br0'
HOST_IFACE = 'eth0'
CLONE_NEWNET = 0x40000000
REAPER_GRACE = 3.0             # s the reaper lets nodes (SIGTERM'd by PDEATHSIG) exit alone
IP_TIMEOUT = 10.0
PROFILE_NAME = 'fastdds_hosts.xml'
HEARTBEAT_PERIOD_NS = 100_000_000
# Reliable writers announce what they hold every heartbeat period, and a reader repairs a gap
# (and only then delivers newer samples, in order) after the next heartbeat: with Fast DDS's
# default 3 s a follower whose link came back waited 3 s for odometry sent 10 ms apart.
HOSTS_PROFILE = """\
<?xml version="1.0" encoding="UTF-8"?>
<!-- Written by formation-run for a run across hosts (formation_control.orchestration.hosts):
     reliable writers send a heartbeat every {period_ms} ms instead of every 3 s, so a reader
     behind a link that came back (or that lost a datagram) is repaired within that time. The
     transports come from FASTDDS_BUILTIN_TRANSPORTS. -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <data_writer profile_name="formation_hosts_writer" is_default_profile="true">
      <times>
        <heartbeatPeriod><sec>0</sec><nanosec>{period_ns}</nanosec></heartbeatPeriod>
      </times>
    </data_writer>
  </profiles>
</dds>
"""


# --- plain facts -------------------------------------------------------------------------

def ip_command() -> str:
    """Return the path of iproute2's ``ip`` (HostError if there is none)."""
    found = shutil.which('ip') or next(
        (p for p in ('/usr/sbin/ip', '/sbin/ip', '/usr/bin/ip', '/bin/ip') if os.path.exists(p)),
        None)
    if found is None:
        raise HostError('iproute2 (the ip command) is not installed')
    return found


def _ip(*args, check=True, timeout=IP_TIMEOUT):
    cmd = [ip_command(), *args]
    try:
        done = subprocess.run(cmd, stdin=subprocess.DEVNULL, capture_output=True, text=True,
                              timeout=timeout)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise HostError(f'{" ".join(cmd)}: {exc}') from None
    if check and done.returncode != 0:
        raise HostError(f'{" ".join(cmd)}: {done.stderr.strip() or done.returncode}')
    return done


def netns_support() -> Tuple[bool, str]:
    """Return (True, '') if network namespaces can be created here, else (False, reason).

    Tries what a run does: create a namespace, give it a veth pair and a bridge, delete it.
    """
    name = f'{PREFIX}probe{os.getpid()}'
    try:
        _ip('netns', 'add', name)
    except HostError as exc:
        return False, f'cannot create a network namespace: {exc}'
    try:
        _ip('-n', name, 'link', 'add', BRIDGE, 'type', 'bridge')
        _ip('-n', name, 'link', 'add', 'p0', 'type', 'veth', 'peer', 'name', 'p1')
        _ip('-n', name, 'link', 'set', 'p0', 'master', BRIDGE)
    except HostError as exc:
        return False, f'no veth pairs or bridges in a network namespace: {exc}'
    finally:
        _ip('netns', 'del', name, check=False)
    return True, ''


def namespaces(prefix: str = PREFIX) -> List[str]:
    """Return the names of the network namespaces starting with ``prefix``."""
    try:
        out = _ip('netns', 'list', check=False).stdout
    except HostError:
        return []
    names = [line.split()[0] for line in out.splitlines() if line.strip()]
    return [n for n in names if n.startswith(prefix)]


def namespace_pids(name: str) -> List[int]:
    """Return the pids of the processes in network namespace ``name``."""
    try:
        out = _ip('netns', 'pids', name, check=False).stdout
    except HostError:
        return []
    return [int(p) for p in out.split() if p.isdigit()]


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f'/proc/{pid}/stat', 'rb') as stream:
            return stream.read().rsplit(b')', 1)[1].split()[0] != b'Z'
    except OSError:
        return False


def remove_namespace(name: str, grace: float = 0.0, spare: Iterable[int] = ()) -> List[int]:
    """Kill what still runs in namespace ``name`` (after ``grace`` s) and delete it.

    Every process in the namespace was started in it by this run.

    Args:
        name: the namespace.
        grace: how long the processes get to end by themselves, in s.
        spare: pids not to kill (the orchestrator itself, a reaper).

    Returns:
        The pids that had to be killed.
    """
    spare = set(spare) | {os.getpid()}
    pids = [p for p in namespace_pids(name) if p not in spare]
    deadline = time.monotonic() + grace
    while pids and time.monotonic() < deadline:
        time.sleep(0.05)
        pids = [p for p in pids if _alive(p)]
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass
    _ip('netns', 'del', name, check=False)
    return pids


def sweep(prefix: str, grace: float = 0.0) -> List[str]:
    """Remove every namespace whose name starts with ``prefix`` (hosts first, the switch last)."""
    names = namespaces(prefix)
    names.sort(key=lambda n: n.endswith(SWITCH))
    for name in names:
        remove_namespace(name, grace)
    return names


# --- entering a namespace (this thread) -----------------------------------------------------

_libc = None


def _setns(fd):
    global _libc
    if _libc is None:
        _libc = ctypes.CDLL(None, use_errno=True)
    if _libc.setns(fd, CLONE_NEWNET) != 0:
        err = ctypes.get_errno()
        raise HostError(f'setns: {os.strerror(err)}')


# --- the network (side effects) ------------------------------------------------------------

class Network:
    """The namespaces of one run: create, run commands in them, cut links, tear down."""

    def __init__(self, hosts: Mapping[str, str], subnet: str, multicast: bool = True,
                 prefix: Optional[str] = None) -> None:
        self.hosts = dict(hosts)                 # name -> address
        self.subnet = ipaddress.IPv4Network(subnet)
        self.multicast = multicast
        self.prefix = prefix or f'{PREFIX}{os.getpid()}-'
        self.switch = self.prefix + SWITCH
        self.namespace = {h: self.prefix + h for h in self.hosts}
        self.port = {h: f'p{i}' for i, h in enumerate(self.hosts)}
        self.created = []
        self.events = []                         # link changes: dicts (host, up, wall_ns)
        self._home = None                        # this thread's own netns while entered
        self._reaper = None
        self._faults = None
        self._stop = threading.Event()

    # -- creation ---------------------------------------------------------------------------
    def create(self) -> 'Network':
        """Create the switch, one namespace per host, veth pairs and addresses."""
        self._start_reaper()
        sw = self.switch
        _ip('netns', 'add', sw)
        self.created.append(sw)
        _ip('-n', sw, 'link', 'add', BRIDGE, 'type', 'bridge')
        _ip('-n', sw, 'link', 'set', BRIDGE, 'up')
        for host, address in self.hosts.items():
            ns, port = self.namespace[host], self.port[host]
            _ip('netns', 'add', ns)
            self.created.append(ns)
            # both ends are created in their namespaces: nothing touches this machine's own
            _ip('-n', sw, 'link', 'add', port, 'type', 'veth', 'peer', 'name', HOST_IFACE,
                'netns', ns)
            _ip('-n', sw, 'link', 'set', port, 'master', BRIDGE)
            if not self.multicast:
                _ip('netns', 'exec', sw, 'bridge', 'link', 'set', 'dev', port, 'mcast_flood',
                    'off', 'mcast_router', '0')
            _ip('-n', sw, 'link', 'set', port, 'up')
            _ip('-n', ns, 'addr', 'add', f'{address}/{self.subnet.prefixlen}', 'dev',
                HOST_IFACE)
            _ip('-n', ns, 'link', 'set', 'lo', 'up')
            _ip('-n', ns, 'link', 'set', HOST_IFACE, 'up')
        return self

    def _start_reaper(self):
        package_root = str(SOURCE_ROOT)
        env = dict(os.environ)
        env['PYTHONPATH'] = os.pathsep.join([package_root] + [
            p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p])
        self._reaper = subprocess.Popen(
            [sys.executable, '-m', 'formation_control.orchestration.hosts', 'reap', self.prefix],
            stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            env=env, start_new_session=True)

    # -- use --------------------------------------------------------------------------------
    def exec_prefix(self, host: str) -> List[str]:
        """Return the argv prefix that runs a command on ``host``."""
        return [ip_command(), 'netns', 'exec', self.namespace[host]]

    def run(self, host: str, argv: Sequence[str], **kwargs: Any) -> subprocess.CompletedProcess:
        """Run ``argv`` on ``host`` to completion (subprocess.run keywords)."""
        return subprocess.run(self.exec_prefix(host) + list(argv), **kwargs)

    def set_link(self, host: str, up: bool) -> None:
        """Bring ``host``'s link to the bridge up or down; record the change."""
        _ip('-n', self.switch, 'link', 'set', self.port[host], 'up' if up else 'down')
        self.events.append({'host': host, 'up': bool(up), 'wall_ns': time.time_ns(),
                            'monotonic': time.monotonic()})

    def enter(self, host: str) -> None:
        """Move this thread (the caller's) into ``host``'s namespace until ``leave``.

        Sockets and threads created meanwhile belong to that namespace: the orchestrator's
        rclpy node, created after this, talks to the hosts.
        """
        if self._home is not None:
            raise HostError('already inside a host namespace')
        home = os.open('/proc/thread-self/ns/net', os.O_RDONLY)
        fd = os.open(f'/run/netns/{self.namespace[host]}', os.O_RDONLY)
        try:
            _setns(fd)
        except HostError:
            os.close(home)
            raise
        finally:
            os.close(fd)
        self._home = home

    def leave(self) -> None:
        """Return this thread to the namespace it was in before ``enter``."""
        if self._home is None:
            return
        try:
            _setns(self._home)
        finally:
            os.close(self._home)
            self._home = None

    def schedule(self, partitions: Sequence[Tuple[str, float, float]], start: float) -> None:
        """Cut and restore links: [(host, at, duration)] seconds after monotonic ``start``."""
        steps = sorted([(start + at, host, False) for host, at, _ in partitions]
                       + [(start + at + d, host, True) for host, at, d in partitions])
        if not steps:
            return

        def run():
            for when, host, up in steps:
                if self._stop.wait(max(0.0, when - time.monotonic())):
                    return
                try:
                    self.set_link(host, up)
                except HostError as exc:
                    self.events.append({'host': host, 'up': up, 'error': str(exc),
                                        'wall_ns': time.time_ns(),
                                        'monotonic': time.monotonic()})
        self._faults = threading.Thread(target=run, name='link-faults', daemon=True)
        self._faults.start()

    # -- teardown ---------------------------------------------------------------------------
    def teardown(self) -> None:
        """Delete every namespace of the run (killing what still runs there); idempotent.

        Interrupts (a second Ctrl-C) do not stop it halfway.
        """
        steps = [self._stop.set, self._join_faults, self.leave]
        steps += [lambda ns=ns: remove_namespace(ns, spare=self._spare())
                  for ns in sorted(self.created, key=lambda n: n == self.switch)]
        steps.append(self._stop_reaper)
        for step in steps:
            for _ in range(3):
                try:
                    step()
                    break
                except KeyboardInterrupt:
                    continue
                except (HostError, OSError):
                    break
        self.created = [n for n in self.created if n in namespaces(self.prefix)]

    def _spare(self):
        return [self._reaper.pid] if self._reaper is not None else []

    def _join_faults(self):
        if self._faults is not None:
            self._faults.join(timeout=5.0)

    def _stop_reaper(self):
        if self._reaper is None:
            return
        try:
            self._reaper.stdin.close()
        except OSError:
            pass
        try:
            self._reaper.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            self._reaper.kill()
            self._reaper.wait()
        self._reaper = None


def reap(prefix: str) -> None:
    """Run the reaper: wait for EOF on stdin (the orchestrator's end), then sweep ``prefix``."""
    for sig in (signal.SIGINT, signal.SIGHUP, signal.SIGPIPE):
        signal.signal(sig, signal.SIG_IGN)
    try:
        while sys.stdin.buffer.read(4096):
            pass
    except OSError:
        pass
    sweep(prefix, grace=REAPER_GRACE)


# --- formation-run glue -------------------------------------------------------------------

class ServerSpec:
    """The discovery server as a process of the run (the NodeSpec attributes it needs)."""

    label = SERVER_LABEL
    role = SERVER_LABEL
    robot = None
    fqn = 'fast-discovery-server'
    respawn = False


def discovery_server_executable() -> str:
    """Return the path of ``fast-discovery-server`` (next to the Python, else on PATH)."""
    beside = Path(sys.executable).parent / 'fast-discovery-server'
    if beside.exists():
        return str(beside)
    found = shutil.which('fast-discovery-server')
    if found is None:
        raise HostError('fast-discovery-server not found (it comes with the Jazzy wheels, in '
                        "the venv's bin/)")
    return found


class Placement:
    """What ``place`` set up for one run: the plan, the network (or None), the server."""

    def __init__(self, plan: 'HostPlan', network: Optional['Network']) -> None:
        self.plan = plan
        self.network = network
        self.server_proc = None
        self.nodes = {}            # host -> [labels]
        self.commands = {}         # label -> the command without the host's prefix

    def started(self, start: float) -> None:
        """Schedule the link faults: the run started stepping at monotonic ``start``."""
        if self.network is not None and self.plan.partitions:
            self.network.schedule(self.plan.partitions, start)

    def teardown(self) -> None:
        """Delete the run's namespaces (killing what still runs there), if there are any."""
        if self.network is not None:
            self.network.teardown()


def place(orch: Any, process_class: type) -> Optional['Placement']:
    """Put the run's processes on their hosts; return a Placement, or None for a local run.

    Called at the end of Orchestrator.prepare: creates the namespaces, prefixes every node's
    command with its host, sets each process's DDS environment (and the orchestrator's own),
    adds the discovery server as the first process, writes ``hosts/<host>.sh`` (how to start
    that host's nodes by hand) and moves the orchestrator's thread into the simulator's host.

    Args:
        orch: the Orchestrator (its plan, processes and run directory).
        process_class: the class of the discovery server's process (processes.NodeProcess).
    """
    sc = orch.scenario
    plan = HostPlan(sc, getattr(orch.args, 'discovery_server', False), orch.domain_id)
    if not plan.active:
        return None
    placement = Placement(plan, None)
    orch.network = placement          # torn down by the orchestrator even if creation fails
    discovery_range = getattr(orch.args, 'discovery_range', 'LOCALHOST')
    if plan.hosts:
        placement.network = Network(plan.hosts, plan.subnet, plan.multicast,
                                    prefix=f'{PREFIX}{os.getpid()}-')
        placement.network.create()    # a partial network is torn down all the same
        profile = orch.run_dir / 'fastdds.xml'
        if profile.exists():
            profile.unlink()          # the shared-memory profile has no use between hosts
        plan.profile = orch.run_dir / PROFILE_NAME
        plan.profile.write_text(HOSTS_PROFILE.format(period_ns=HEARTBEAT_PERIOD_NS,
                                                     period_ms=HEARTBEAT_PERIOD_NS // 10**6),
                                encoding='utf-8')
    for proc in orch.procs:
        proc.env = plan.environment(proc.env, proc.spec.role, discovery_range)
    if plan.server is not None:
        host, address, port = plan.server
        env = plan.environment(orch.procs[0].env, SERVER_LABEL, discovery_range)
        env.pop('ROS_DISCOVERY_SERVER', None)      # it is the server, not a client
        command = [discovery_server_executable(), '-i', '0', '-l', address, '-p', str(port)]
        server = process_class(ServerSpec(), command, orch.run_dir / 'logs' /
                               f'{SERVER_LABEL}.log', env, str(orch.run_dir))
        orch.procs.insert(0, server)
        placement.server_proc = server
    for proc in orch.procs:
        host = plan.host_of(proc.spec)
        placement.nodes.setdefault(host, []).append(proc.label)
        placement.commands[proc.label] = list(proc.command)
        if placement.network is not None:
            proc.command = placement.network.exec_prefix(host) + proc.command
    own = plan.environment(os.environ, 'monitor', discovery_range)
    for variable in set(os.environ) - set(own):
        del os.environ[variable]
    os.environ.update(own)
    write_host_scripts(orch, placement)
    if placement.network is not None:
        placement.network.enter(plan.monitor_host)
    if not orch.args.quiet:
        orch.progress.say(plan.describe())
        for host, labels in placement.nodes.items():
            where = f'{host} ({plan.hosts[host]})' if host in plan.hosts else host
            orch.progress.say(f'  {where}: {", ".join(labels)}')
    return placement


def write_host_scripts(orch: Any, placement: 'Placement') -> None:
    """Write ``hosts/<host>.sh``: the environment and commands of that host's processes.

    Each is what a real machine of that name would run (paths are those of this run).

    Args:
        orch: the Orchestrator (its processes and run directory).
        placement: what ``place`` set up.
    """
    folder = orch.run_dir / 'hosts'
    folder.mkdir(exist_ok=True)
    keys = ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE', 'FASTDDS_BUILTIN_TRANSPORTS',
            'ROS_STATIC_PEERS', 'ROS_DISCOVERY_SERVER', 'ROS_SUPER_CLIENT') + PROFILE_VARIABLES
    for host, labels in placement.nodes.items():
        lines = ['#!/bin/sh',
                 f'# Host {host} of run {orch.run_dir.name} ({placement.plan.describe()}).',
                 '# What formation-run started there; on a real machine run the same from',
                 '# the run directory (copy params/ along).',
                 f'cd {shlex.quote(str(orch.run_dir))}']
        for proc in orch.procs:
            if proc.label not in labels:
                continue
            env = ' '.join(f'{k}={shlex.quote(proc.env[k])}' for k in keys if k in proc.env)
            argv = placement.commands[proc.label]
            lines.append(f'env {env} {" ".join(shlex.quote(a) for a in argv)} &')
        lines.append('wait')
        (folder / f'{host}.sh').write_text('\n'.join(lines) + '\n', encoding='utf-8')


def teardown(placement: Optional['Placement']) -> None:
    """Tear down what ``place`` set up (None: nothing); safe to call more than once."""
    if placement is not None:
        placement.teardown()


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run ``python -m formation_control.orchestration.hosts reap|sweep PREFIX`` or ``check``."""
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) == 2 and argv[0] == 'reap':
        reap(argv[1])
        return 0
    if len(argv) == 2 and argv[0] == 'sweep':
        for name in sweep(argv[1]):
            print(f'removed {name}')
        return 0
    if argv == ['check']:
        ok, reason = netns_support()
        print('network namespaces: ' + ('available' if ok else reason))
        return 0 if ok else 1
    print('usage: python -m formation_control.orchestration.hosts check | sweep PREFIX | '
          'reap PREFIX', file=sys.stderr)
    return 2


if __name__ == '__main__':
    sys.exit(main())
