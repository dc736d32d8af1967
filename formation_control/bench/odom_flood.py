"""Odometry flood: does a realtime follower keep its control rate when odometry floods it.

One follower_controller process (realtime, T = 10 ms) is fed by this process: the leader's
odometry at 100 Hz and the follower's own odometry first at 100 Hz, then at ``--rate`` Hz. For
each phase it prints the odometry rate achieved, the follower's commands/s and controller
steps/s as received here, and the follower's CPU time per second (from /proc/<pid>/stat).
A follower whose input handling costs more than the odometry's arrival interval falls behind
without bound (its executor runs events in arrival order) and its steps/s drop towards 0.

Run it inside ``test/isolated.sh`` on a shared machine; ``taskset -c 0`` beside two busy
loops emulates a slow one::

    taskset -c 0 python -m formation_control.bench.odom_flood --rate 2000 --duration 3

or, to flood harder than one core can send, the flooder on CPU 1 and the follower on CPU 0
beside two busy loops pinned there (``taskset -c 0 python3 -c 'while True: pass' &``, twice)::

    taskset -c 1 python -m formation_control.bench.odom_flood --rate 5000 --follower-cpu 0
"""

import argparse
import math
import os
from pathlib import Path
import subprocess
import sys
import tempfile
import time
from typing import Collection, Optional, Sequence, TYPE_CHECKING

if TYPE_CHECKING:
    from nav_msgs.msg import Odometry

PERIOD = 0.01
PARAMS = {'use_sim_time': False, 'mode': 'realtime', 'leader': 'robot1', 'desired_l': 0.26,
          'desired_psi': math.pi / 2, 'controller': 'dit_smc_ndob', 'control_period': PERIOD,
          'robot_radius': 0.05, 'a_max': 2.0, 'odom_timeout': 0.3}


def cpu_seconds(pid: int) -> float:
    """Return the user + system CPU time (s) of process ``pid`` (Linux /proc)."""
    with open(f'/proc/{pid}/stat') as f:
        fields = f.read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def start_follower(domain: int, workdir: Path, cpus: Optional[Collection[int]] = None
                   ) -> subprocess.Popen:
    """Start the follower of /robot1 as /robot2, on the CPUs ``cpus`` if given; return it."""
    import yaml
    path = os.path.join(workdir, 'follower.yaml')
    with open(path, 'w') as f:
        yaml.safe_dump({'/**': {'ros__parameters': PARAMS}}, f)
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED='1')
    return subprocess.Popen(
        [sys.executable, '-m', 'formation_control.nodes.follower_controller', '--ros-args',
         '-r', '__ns:=/robot2', '--params-file', path], env=env,
        stdout=open(os.path.join(workdir, 'follower.out'), 'w'), stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL, start_new_session=True,
        preexec_fn=None if cpus is None else lambda: os.sched_setaffinity(0, cpus))


def odom(stamp_ns: int, x: float, y: float, v: float) -> 'Odometry':
    """Return an Odometry message in frame world at (x, y), heading 0, speed v."""
    from nav_msgs.msg import Odometry
    msg = Odometry()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    msg.header.frame_id = 'world'
    msg.pose.pose.position.x, msg.pose.pose.position.y = x, y
    msg.pose.pose.orientation.w = 1.0
    msg.twist.twist.linear.x = v
    return msg


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the baseline and the flood phase; print one line per phase."""
    parser = argparse.ArgumentParser(prog='python -m formation_control.bench.odom_flood',
                                     description=__doc__.split('\n')[0])
    parser.add_argument('--rate', type=float, default=1000.0, help='flood rate (Hz)')
    parser.add_argument('--duration', type=float, default=3.0, help='seconds per phase')
    parser.add_argument('--domain-id', type=int, default=117)
    parser.add_argument('--follower-cpu', type=int, default=None,
                        help='pin the follower to this CPU (the flooder may run on another)')
    args = parser.parse_args(argv)
    if not (args.rate > 0 and args.duration > 0):
        print('odom_flood: --rate and --duration must be > 0', file=sys.stderr)
        return 2
    os.environ['ROS_DOMAIN_ID'] = str(args.domain_id)
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from geometry_msgs.msg import AccelStamped, Vector3Stamped
    from nav_msgs.msg import Odometry
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    with tempfile.TemporaryDirectory() as workdir:
        proc = start_follower(args.domain_id, workdir,
                              None if args.follower_cpu is None else {args.follower_cpu})
        rclpy.init()
        try:
            node = rclpy.create_node('odom_flood')
            lead = node.create_publisher(Odometry, '/robot1/odom', qos)
            own = node.create_publisher(Odometry, '/robot2/odom', qos)
            commands, steps = [], []
            cmd_sub = node.create_subscription(AccelStamped, '/robot2/cmd_accel',
                                               lambda m: commands.append(time.monotonic()), qos)
            err_sub = node.create_subscription(Vector3Stamped, '/robot2/formation/error',
                                               lambda m: steps.append(time.monotonic()), qos)
            from rclpy.executors import SingleThreadedExecutor
            executor = SingleThreadedExecutor()
            executor.add_node(node)
            deadline = time.monotonic() + 30.0
            while (lead.get_subscription_count() < 1 or own.get_subscription_count() < 1
                   or cmd_sub.get_publisher_count() < 1 or err_sub.get_publisher_count() < 1):
                executor.spin_once(timeout_sec=0.05)
                if time.monotonic() > deadline or proc.poll() is not None:
                    print('odom_flood: the follower did not come up', file=sys.stderr)
                    return 1
            clock = node.get_clock()
            print(f'follower pid {proc.pid}, T = {PERIOD * 1e3:g} ms, '
                  f'{args.duration:g} s per phase')
            for name, rate in (('baseline', 100.0), ('flood', args.rate)):
                start = tick = time.monotonic()
                cpu0 = cpu_seconds(proc.pid)
                sent = 0
                next_lead = start
                while time.monotonic() < start + args.duration:
                    now = clock.now().nanoseconds
                    if time.monotonic() >= next_lead:
                        lead.publish(odom(now, 0.0, 0.0, 0.2))
                        next_lead += PERIOD
                    own.publish(odom(now, -0.3, 0.0, 0.2))
                    sent += 1
                    tick += 1.0 / rate
                    executor.spin_once(timeout_sec=0.0)   # count what arrives, even if behind
                    while time.monotonic() < tick:
                        executor.spin_once(timeout_sec=max(0.0, tick - time.monotonic()))
                end = time.monotonic()
                cpu = cpu_seconds(proc.pid) - cpu0
                span = end - start - 0.2          # 0.2 s: the previous phase's messages in flight
                n_cmd = sum(1 for t in commands if start + 0.2 <= t < end)
                n_step = sum(1 for t in steps if start + 0.2 <= t < end)
                print(f'{name:9s} {sent / (end - start):6.0f} odometry/s: '
                      f'{n_cmd / span:4.0f} commands/s, {n_step / span:4.0f} steps/s '
                      f'(expected {1 / PERIOD:.0f}); follower CPU {cpu / (end - start):.2f} s/s')
            return 0
        finally:
            proc.send_signal(2)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
            rclpy.try_shutdown()


if __name__ == '__main__':
    sys.exit(main())
