"""Stop a run's processes in stages without waiting for each stage's DDS teardown.

The stages stop in order (controllers, then the simulator): a stage's exit flush needs the
next stage's readers. What the next stage waits for is that flush, not the process's end: a
node destroys its publishers right after its flush (ros.runtime.run), so once the graph no
longer shows them, the next stage gets its SIGINT while the previous one tears Fast DDS down
(measured 1.5-3.5 s per stage on the loaded 2-core machine, which made a normal stop take
5-9 s). A stage whose publishers were never seen in the graph waits for its processes' ends,
as before.

Every process then gets the rest of its SIGINT wait to end, then SIGTERM, then SIGKILL
(``timeouts``), as formation-run's stop_processes does (reap, after the recorder's stop).
"""

import signal
import time
from typing import Callable, Dict, Sequence, TYPE_CHECKING

from formation_control.core.interfaces import FORMATION_TOPICS

if TYPE_CHECKING:
    from rclpy.node import Node

    from formation_control.formation.node_params import NodeSpec
    from formation_control.orchestration.processes import NodeProcess


def stop_stage(procs: Sequence['NodeProcess'], flushed: Callable[['NodeProcess'], bool],
               timeout: float, signalled: Dict['NodeProcess', float],
               idle: Callable[[], None] = lambda: time.sleep(0.02)) -> None:
    """SIGINT ``procs``; return once each has flushed (or ended), or after ``timeout`` s.

    Args:
        procs: NodeProcess objects of one stage.
        flushed: flushed(proc) -> True once proc's publishers are gone from the graph (False
            while they are there or when they could not be seen: then only its end counts).
        timeout: the SIGINT wait in s.
        signalled: {proc: monotonic time of its SIGINT}, filled in for reap().
        idle: called between two looks (spins the monitor).
    """
    procs = [p for p in procs if p.popen is not None and p.group_alive()]
    for proc in procs:
        proc.signal(signal.SIGINT)
        proc.stop_signal = signal.SIGINT
        signalled[proc] = time.monotonic()
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and any(p.group_alive() and not flushed(p)
                                              for p in procs):
        idle()


def reap(signalled: Dict['NodeProcess', float], timeouts: Sequence[float],
         idle: Callable[[], None] = lambda: time.sleep(0.02)) -> None:
    """Wait for the SIGINTed processes; SIGTERM, then SIGKILL, those that outlive their waits.

    Sets each process's stop_code (and stop_signal, the strongest signal sent).

    Args:
        signalled: {proc: monotonic time of its SIGINT} (stop_stage).
        timeouts: the waits after SIGINT, SIGTERM and SIGKILL in s, each counted from the
            process's SIGINT.
        idle: called between two looks (spins the monitor).
    """
    procs = list(signalled)
    for k, sig in enumerate((signal.SIGTERM, signal.SIGKILL), start=1):
        limit = sum(timeouts[:k])
        while any(p.group_alive() and time.monotonic() < signalled[p] + limit for p in procs):
            idle()
        for proc in procs:
            if proc.group_alive():
                proc.signal(sig)
                proc.stop_signal = sig
    end = max(signalled.values(), default=time.monotonic()) + sum(timeouts)
    while any(p.group_alive() for p in procs) and time.monotonic() < end:
        idle()
    for proc in procs:
        try:
            proc.popen.wait(timeout=1.0)
        except Exception:  # noqa: BLE001 - subprocess.TimeoutExpired: reported by the caller
            pass
        proc.stop_code = proc.popen.returncode


def flush_probe(node: 'Node', procs: Sequence['NodeProcess'], plan: Sequence['NodeSpec'],
                robots: Sequence[str]) -> Callable[['NodeProcess'], bool]:
    """Return flushed(proc): True once any publisher proc had at the stop is gone.

    A node destroys its publishers right after its exit flush (and a process of several nodes
    flushes them all first), so the first of them missing from ``node``'s graph (the
    orchestrator's monitor) means the flush is done. A process whose publishers the graph
    does not show (a discovery server) counts only when it has ended.

    Args:
        node: an rclpy node on the run's domain.
        procs: the run's NodeProcess objects.
        plan: the run's NodeSpecs (the followers of a shared follower process).
        robots: the scenario's robot names.
    """
    def publishing(names, topic):
        return any(f'{i.node_namespace.rstrip("/")}/{i.node_name}' in names
                   for i in node.get_publishers_info_by_topic(topic))

    watched = {}
    for proc in procs:
        spec = proc.spec
        if spec.role == 'sim':
            watched[proc] = ({spec.fqn}, [f'/{r}/odom' for r in robots]
                             + ['/clock', '/unicycle_sim/min_distance'])
        elif spec.role in ('leader', 'follower'):
            specs = ([s for s in plan if s.role == 'follower'] if spec.robot is None
                     else [spec])
            topics = []
            for s in specs:
                topics.append(f'/{s.robot}/cmd_accel')
                if s.role == 'follower':
                    topics += [f'/{s.robot}/formation/{t}' for t in FORMATION_TOPICS]
                else:
                    topics.append(f'/{s.robot}/path')
            watched[proc] = ({s.fqn for s in specs}, topics)
    watched = {p: (names, [t for t in topics if publishing(names, t)])
               for p, (names, topics) in watched.items()}

    def flushed(proc):
        names, topics = watched.get(proc, (None, ()))
        return bool(topics) and not all(publishing(names, t) for t in topics)
    return flushed
