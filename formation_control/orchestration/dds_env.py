"""The environment of the run's processes: domain, discovery range, Fast DDS profile, commands."""

import os
from pathlib import Path
import sys
from typing import Dict, List, Mapping, Optional, TYPE_CHECKING, Union

from formation_control import SOURCE_ROOT
from formation_control.ros import exit_report
from formation_control.formation import node_params
from formation_control.orchestration.errors import PROG, UsageError
from formation_control.orchestration.processes import NodeProcess

if TYPE_CHECKING:
    from formation_control.formation.node_params import NodeSpec


DISCOVERY_RANGES = ('LOCALHOST', 'SUBNET', 'SYSTEM_DEFAULT', 'OFF')


def discovery_range(given: Optional[str], environ: Mapping[str, str]) -> str:
    """Return the discovery range: given, else $ROS_AUTOMATIC_DISCOVERY_RANGE, else LOCALHOST.

    Under LOCALHOST, rmw_fastrtps adds its own shared-memory transport whatever
    FASTDDS_BUILTIN_TRANSPORTS selects (measured: a node with FASTDDS_BUILTIN_TRANSPORTS=UDPv4
    maps /dev/shm/fastrtps_port* segments under LOCALHOST, none under SUBNET), so a request
    for UDP only on one machine gets a warning that names SUBNET.

    Args:
        given: ``--discovery-range``, or None.
        environ: the environment to read the variable from.

    Raises:
        UsageError: the range is not one of DISCOVERY_RANGES.
    """
    value = given
    if value is None:
        value = environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE', '').strip() or 'LOCALHOST'
        if value not in DISCOVERY_RANGES:
            raise UsageError(f'ROS_AUTOMATIC_DISCOVERY_RANGE={value!r} is not one of '
                             + ', '.join(DISCOVERY_RANGES))
    transports = environ.get('FASTDDS_BUILTIN_TRANSPORTS', '')
    if value == 'LOCALHOST' and transports and not transports.upper().startswith(
            ('DEFAULT', 'SHM')):
        print(f'{PROG}: warning: FASTDDS_BUILTIN_TRANSPORTS={transports} with discovery range '
              'LOCALHOST: rmw_fastrtps still adds shared memory between processes on one '
              'machine; for UDP only use --discovery-range SUBNET', file=sys.stderr)
    return value


FASTDDS_PROFILE = """\
<?xml version="1.0" encoding="UTF-8"?>
<!-- Written by formation-run for the processes of one run (FASTRTPS_DEFAULT_PROFILES_FILE).
     Fast DDS's shared-memory transport queues at most 512 messages per receiving port by
     default: when the recorder falls behind the lockstep loop for a few tens of ms (a busy
     machine), later messages are dropped at the transport and the publishers' keep-last
     history (depth 10) is already past them when the reliable protocol asks again. Bigger
     port queues and segments let a reader lag by seconds without losing anything. -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>formation_run_shm</transport_id>
        <type>SHM</type>
        <segment_size>{segment_size}</segment_size>
        <port_queue_capacity>{port_queue_capacity}</port_queue_capacity>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>formation_run_udp</transport_id>
        <type>UDPv4</type>
      </transport_descriptor>
    </transport_descriptors>
    <!-- A reliable writer learns that a reader holds its last sample from the reader's
         acknowledgement, which follows the writer's next heartbeat: every 3 s by default, so
         a node's exit flush waited up to 2-3 s for it (measured: 2.005 s for a follower's
         cmd_accel). Every 100 ms the flush takes at most that. -->
    <data_writer profile_name="formation_run_writer" is_default_profile="true">
      <times>
        <heartbeatPeriod><sec>0</sec><nanosec>100000000</nanosec></heartbeatPeriod>
      </times>
    </data_writer>
    <participant profile_name="formation_run" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>formation_run_shm</transport_id>
          <transport_id>formation_run_udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
"""


WRITER_PROFILE = """\
<?xml version="1.0" encoding="UTF-8"?>
<!-- Written by formation-run for the processes of one run whose transports the environment
     selects (FASTDDS_BUILTIN_TRANSPORTS): reliable writers send a heartbeat every 100 ms
     instead of every 3 s, so a node's exit flush does not wait seconds for the last
     acknowledgement (see fastdds.xml of a run with the default transports). -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <data_writer profile_name="formation_run_writer" is_default_profile="true">
      <times>
        <heartbeatPeriod><sec>0</sec><nanosec>100000000</nanosec></heartbeatPeriod>
      </times>
    </data_writer>
  </profiles>
</dds>
"""


SHM_SEGMENT_SIZE = 8 * 1024 * 1024   # bytes per participant (default 512 KiB)


SHM_PORT_QUEUE_CAPACITY = 16384      # messages per receiving port (default 512)


PROFILE_VARIABLES = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')


def fastdds_profile(run_dir: Path, environ: Optional[Mapping[str, str]] = None
                    ) -> Optional[Path]:
    """Write the run's Fast DDS profile; return its path, or None if the user configures DDS.

    Nothing is written when the environment already names a profiles file or uses another
    middleware. When it selects the builtin transports (FASTDDS_BUILTIN_TRANSPORTS) only the
    writers' 100 ms heartbeat is written (WRITER_PROFILE), the transports stay the user's.

    Args:
        run_dir: the run directory (the profile is written there).
        environ: the environment to look at (default: os.environ).
    """
    environ = os.environ if environ is None else environ
    rmw = environ.get('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    if any(environ.get(v) for v in PROFILE_VARIABLES) or not rmw.startswith('rmw_fastrtps'):
        return None
    path = Path(run_dir) / 'fastdds.xml'
    if environ.get('FASTDDS_BUILTIN_TRANSPORTS'):
        path.write_text(WRITER_PROFILE, encoding='utf-8')
        return path
    path.write_text(FASTDDS_PROFILE.format(segment_size=SHM_SEGMENT_SIZE,
                                           port_queue_capacity=SHM_PORT_QUEUE_CAPACITY),
                    encoding='utf-8')
    return path


def child_environment(domain_id: int, discovery_range: str, run_dir: Path) -> Dict[str, str]:
    """Return the environment of the run's processes (and set the orchestrator's own)."""
    env = dict(os.environ)
    package_root = str(SOURCE_ROOT)
    path = [package_root] + [p for p in env.get('PYTHONPATH', '').split(os.pathsep)
                             if p and p != package_root]
    env.update({
        'ROS_DOMAIN_ID': str(domain_id),
        'ROS_AUTOMATIC_DISCOVERY_RANGE': discovery_range,
        'PYTHONPATH': os.pathsep.join(path),
        'PYTHONUNBUFFERED': '1',
        'ROS_LOG_DIR': str(Path(run_dir) / 'logs' / 'ros'),
        'RCUTILS_COLORIZED_OUTPUT': '0',
        exit_report.ENV_VAR: str(Path(run_dir) / 'logs' / exit_report.FILE_NAME),
    })
    env.pop('ROS_LOCALHOST_ONLY', None)
    profile = fastdds_profile(run_dir, env)
    if profile is not None:
        for variable in PROFILE_VARIABLES:
            env[variable] = str(profile)
    return env


def node_command(spec: 'NodeSpec', params_path: Union[str, Path]) -> List[str]:
    """Return the argv that starts ``spec``'s node from the running Python."""
    cmd = [sys.executable, '-m', spec.module, '--ros-args']
    if spec.namespace:
        cmd += ['-r', f'__ns:={spec.namespace}']
    if spec.role == 'recorder':
        cmd += ['-r', f'__node:={spec.node_name}']
    return cmd + ['--params-file', str(params_path)]


def group_followers(procs: List['NodeProcess'], run_dir: Path, env: Dict[str, str]
                    ) -> List['NodeProcess']:
    """Replace the follower processes by one ``follower_controller --robots ...`` process.

    Its params file ``params/followers_follower_controller.yaml`` holds every follower's
    parameters keyed by its node (``/<robot>/follower_controller:``); each node behaves
    exactly as when run alone (the lockstep run still reproduces the offline loop).

    Args:
        procs: the run's processes in start order.
        run_dir: the run directory (for params/ and logs/).
        env: the processes' environment.

    Returns:
        ``procs`` with the followers replaced by the one process, where the first stood.
    """
    followers = [p for p in procs if p.spec.role == 'follower']
    if len(followers) < 2:
        return procs
    run_dir = Path(run_dir)
    label = f'followers_{node_params.FOLLOWER_NODE}'
    params_path = run_dir / 'params' / f'{label}.yaml'
    texts = []
    for proc in followers:
        text = node_params.params_file_text(proc.spec.params)
        texts.append(f'{proc.spec.fqn}:' + text[len('/**:'):])
    params_path.write_text(''.join(texts), encoding='utf-8')
    robots = [p.spec.robot for p in followers]
    spec = node_params.NodeSpec(label, 'follower', f'{node_params.FOLLOWER_NODE} (--robots '
                                f'{" ".join(robots)})', {},
                                respawn=any(p.spec.respawn for p in followers))
    command = [sys.executable, '-m', spec.module, '--robots', *robots, '--ros-args',
               '--params-file', str(params_path)]
    group = NodeProcess(spec, command, run_dir / 'logs' / f'{label}.log', env, str(run_dir))
    index = procs.index(followers[0])
    rest = [p for p in procs if p.spec.role != 'follower']
    return rest[:index] + [group] + rest[index:]
