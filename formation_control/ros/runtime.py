"""The one node runtime: init, signals, executor loop, watchdogs, flush, exit report."""

import sys
import time

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

from formation_control.controllers import ParameterError
from formation_control.ros import exit_report


def flush_publishers(publishers, timeout=5.0):
    """Wait, at most ``timeout`` s in all, until every reader acknowledged all we published.

    Called before a node is destroyed (with ``node.publishers``): a reliable reader that lags
    (the recorder on a busy machine) still gets the last messages instead of losing them with
    the writer. Returns the topics whose readers did not acknowledge everything in time
    ([] when all did); the rest of the budget's publishers are not waited for then.
    """
    from rclpy.duration import Duration
    publishers = list(publishers)
    deadline = time.monotonic() + timeout
    for k, pub in enumerate(publishers):
        left = deadline - time.monotonic()
        try:
            if left <= 0.0 or not pub.wait_for_all_acked(
                    Duration(nanoseconds=int(left * 1e9))):
                return [p.topic_name for p in publishers[k:]]
        except _rclpy.RCLError:        # the context is gone: nothing more can be confirmed
            return [p.topic_name for p in publishers[k:]]
    return []


def flush_and_report(node, timeout=5.0):
    """Flush ``node``'s publishers; warn on its logger naming the topics not confirmed."""
    unconfirmed = flush_publishers(node.publishers, timeout)
    if unconfirmed:
        node.get_logger().warning(f'not every reader acknowledged everything within '
                                  f'{timeout:g} s (the last messages may be lost to it): '
                                  + ', '.join(unconfirmed))
    return unconfirmed


def spin(nodes, stop=None):
    """Drive ``nodes`` with one EventsExecutor until shutdown or until ``stop`` is non-empty."""
    from rclpy.experimental import EventsExecutor
    executor = EventsExecutor()
    for node in nodes:
        executor.add_node(node)
    stop = [] if stop is None else stop
    try:
        # rclpy 7.1.6: EventsExecutor.spin() and spin_once() without a timeout never run
        # callbacks; a loop of spin_once(timeout_sec) does.
        while not stop and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        for node in nodes:
            executor.remove_node(node)
        executor.shutdown(timeout_sec=1.0)


def run(factories, args=None, name='node', shutdown_timeout=7.0, teardown_timeout=5.0):
    """Init rclpy, build one node per factory, spin them together; return the exit code.

    0 after Ctrl-C / SIGTERM, 2 when a node refused its parameters (it logged the one error
    line) or the ROS arguments are invalid. SIGINT and SIGTERM end the loop through our own
    handlers, so the context is still up for each node's exit log (``node.summary()``) and
    its structured report (``node.exit_report()``, formation_control.ros.exit_report).

    Two watchdogs dump the Python stacks and end a hung exit: while the nodes log and flush
    their last messages (``shutdown_timeout`` s), with exit code 1, a failure (messages may
    be lost); then while the nodes and the context are destroyed (``teardown_timeout`` s), by
    SIGALRM, which the orchestrator reports as a warning (``teardown_hangs``). Tearing Fast
    DDS down hung twice in clean-clone CI (once in rmw_destroy_node, once in the
    participant's destruction), each time after every message had been flushed.
    Both together stay within the orchestrator's SIGINT and SIGTERM waits (10 s + 3 s).
    """
    import faulthandler
    import signal
    from rclpy.signals import SignalHandlerOptions
    stop = []

    def on_signal(signum, frame):
        stop.append(signum)
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # noqa: B902 - bad --ros-args, e.g. an unreadable params file
        print(f'{name}: error: {exc}', file=sys.stderr)
        return 2
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, on_signal)
    nodes = []
    code = 0
    try:
        for factory in factories:
            nodes.append(factory())
        spin(nodes, stop)
    except ParameterError:
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        faulthandler.dump_traceback_later(shutdown_timeout, exit=True)
        try:
            for node in nodes:
                if code == 0 and hasattr(node, 'exit_report') and rclpy.ok():
                    report = node.exit_report()
                    node.get_logger().info(f'exiting: {node.summary(report)}')
                    exit_report.write(report)
                if code == 0 and rclpy.ok():
                    flush_and_report(node)
        finally:
            faulthandler.cancel_dump_traceback_later()
        # SIGALRM's default action ends the process; faulthandler's handler (chained) dumps the
        # stacks first. Neither needs the GIL, which a call hung in the middleware may hold.
        faulthandler.register(signal.SIGALRM, chain=True)
        signal.setitimer(signal.ITIMER_REAL, teardown_timeout)
        try:
            for node in nodes:
                node.destroy_node()
            rclpy.try_shutdown()
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0.0)
            faulthandler.unregister(signal.SIGALRM)
    return code
