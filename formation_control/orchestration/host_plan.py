"""HostPlan: which process of a run goes on which host, and how DDS finds the others (pure).

No side effects: the plan only computes hosts, addresses and each process's DDS environment;
formation_control.orchestration.hosts makes the network and starts the processes on it.
"""

import ipaddress
from typing import Any, Dict, Mapping, TYPE_CHECKING

if TYPE_CHECKING:
    from formation_control.formation.scenario import Scenario

__all__ = ['DDS_VARIABLES', 'HostError', 'HostPlan', 'LOCAL', 'LOCAL_SERVER_PORT_BASE',
           'PROFILE_VARIABLES', 'SERVER_LABEL', 'SERVER_PORT', 'UDP_TRANSPORTS']

LOCAL = 'local'
SERVER_PORT = 11811            # fast-discovery-server in the hosts' network
LOCAL_SERVER_PORT_BASE = 5100  # local runs: 5100 + domain id (below every DDS port)
SERVER_LABEL = 'discovery_server'
# UDP only, with 4 MiB socket buffers: the recorder takes every topic on one socket, and with
# the kernel's default (208 KiB) it overflowed when the lockstep loop ran 5x real time
# (RcvbufErrors in the base namespace's /proc/net/snmp; the lost samples at the end of a run
# were not repaired before the writers exited). net.core.rmem_max caps what a socket gets.
UDP_TRANSPORTS = 'UDPv4?sockets_size=4194304'
PROFILE_VARIABLES = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')
DDS_VARIABLES = ('ROS_STATIC_PEERS', 'ROS_DISCOVERY_SERVER', 'ROS_SUPER_CLIENT')


class HostError(RuntimeError):
    """The hosts could not be set up (no ``ip``, no permission, a failing command)."""


class HostPlan:
    """Where each process of a run goes and how DDS finds the others (no side effects).

    ``hosts`` {name: address} (empty: everything local); ``discovery`` multicast | peers |
    server; ``multicast`` whether the bridge forwards multicast; ``server`` (host, address,
    port) of the discovery server or None.
    """

    def __init__(self, scenario: 'Scenario', discovery_server: bool = False, domain_id: int = 0
                 ) -> None:
        net = scenario.network or {}
        self.scenario = scenario
        self.hosts = dict(scenario.hosts)
        self.subnet = ipaddress.IPv4Network(net.get('subnet', '10.201.0.0/24'))
        self.discovery = 'server' if discovery_server else net.get('discovery', 'multicast')
        self.multicast = net.get('multicast')
        if self.multicast is None:
            self.multicast = self.discovery == 'multicast'
        self.partitions = list(net.get('partitions', []))
        self.simulator = net.get('simulator', LOCAL)
        self.recorder = net.get('recorder', LOCAL)
        self.server = None
        self.profile = None            # the run's HOSTS_PROFILE file, once written
        if self.discovery == 'server':
            if self.hosts:
                host = net.get('discovery_server', self.simulator)
                self.server = (host, self.hosts[host], SERVER_PORT)
            else:
                self.server = (LOCAL, '127.0.0.1', LOCAL_SERVER_PORT_BASE + int(domain_id))

    @property
    def active(self) -> bool:
        """Whether the run differs from a plain local run at all."""
        return bool(self.hosts) or self.server is not None

    def host_of(self, spec: Any) -> str:
        """Return the host a node (a node_params.NodeSpec, or the server) runs on."""
        if not self.hosts:
            return LOCAL
        if spec.role == 'sim':
            return self.simulator
        if spec.role == 'recorder':
            return self.recorder
        if spec.role == SERVER_LABEL:
            return self.server[0]
        if spec.robot is None:        # several followers in one process: one host for all
            found = {self.scenario.robots[f].host for f in self.scenario.followers}
            if len(found) != 1:
                raise HostError('followers on different hosts cannot share one process')
            return found.pop()
        return self.scenario.robots[spec.robot].host

    @property
    def monitor_host(self) -> str:
        """The host of the orchestrator's own node: the simulator's."""
        return self.simulator if self.hosts else LOCAL

    def environment(self, env: Mapping[str, str], role: str,
                    discovery_range: str = 'LOCALHOST') -> Dict[str, str]:
        """Return ``env`` with the DDS settings of a process of ``role`` on this plan.

        ``role`` is a node role (sim, leader, follower, recorder), ``monitor`` for the
        orchestrator's node, SERVER_LABEL for the discovery server (the caller drops its
        ROS_DISCOVERY_SERVER). Across hosts the run's shared-memory profile is replaced by
        HOSTS_PROFILE and the transports are UDPv4 only.

        Args:
            env: the environment to start from (not changed).
            role: as above.
            discovery_range: ROS_AUTOMATIC_DISCOVERY_RANGE of a local run.
        """
        env = dict(env)
        for variable in DDS_VARIABLES:
            env.pop(variable, None)
        if self.hosts:
            env['FASTDDS_BUILTIN_TRANSPORTS'] = UDP_TRANSPORTS
            for variable in PROFILE_VARIABLES:
                env.pop(variable, None)
                if self.profile is not None:
                    env[variable] = str(self.profile)
            env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = ('SUBNET' if discovery_range == 'LOCALHOST'
                                                    else discovery_range)
        if self.discovery == 'peers' and self.hosts:
            env['ROS_STATIC_PEERS'] = ';'.join(self.hosts.values())
        if self.server is not None:
            _, address, port = self.server
            env['ROS_DISCOVERY_SERVER'] = f'{address}:{port}'
            if role in ('recorder', 'monitor'):
                env['ROS_SUPER_CLIENT'] = 'TRUE'   # they need every endpoint of the graph
        return env

    def describe(self) -> str:
        """Return one line naming the hosts, their addresses and the discovery."""
        if not self.hosts:
            _, address, port = self.server
            return f'discovery server on {address}:{port} (local run)'
        if self.discovery == 'server':
            how = 'discovery server on {}:{}'.format(*self.server[1:])
        else:
            how = {'multicast': 'multicast discovery', 'peers': 'static peers'}[self.discovery]
        return (f'{len(self.hosts)} hosts (network namespaces) on {self.subnet}, UDPv4 only, '
                f'{how}' + ('' if self.multicast else ', no multicast on the bridge'))
