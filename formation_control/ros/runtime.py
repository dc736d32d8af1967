"""The one node runtime: init, signals, executor loop, watchdogs, flush, exit report.

Every node's ``main`` is ``run([NodeClass], args, NODE_NAME)``. What a node does specially at
exit is a hook the runtime calls, each optional (duck-typed):

* ``stop_code()``: polled between executor turns; an int ends the loop with that exit code
  (the recorder after a write error), None goes on;
* ``finish()``: after the loop, with the context still up, before any exit figure is taken:
  the node's last act (the simulator publishes its final minimum distance; the recorder drains
  its subscriptions and finalises the bag). It returns an exit code (None: 0). It runs without
  a watchdog, and a second SIGINT or SIGTERM cannot interrupt it: the runtime's own handlers
  only ask the loop to end, which it already has;
* ``exit_report()`` and ``summary(report)``: the structured report
  (formation_control.ros.exit_report) written once, and its words logged as
  ``exiting: <summary>`` (no ``summary``: no exit log line);
* then every node's publishers are flushed (``flush_and_report``) and the nodes destroyed.

A node refuses to start by raising ParameterError from its constructor after logging the one
line (``configure`` does both): exit code 2. StartError (a cause other than a parameter, e.g.
the recorder's bag cannot be created) is logged here as one fatal line: exit code 1.
"""

import faulthandler
import signal
import sys
import time

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.signals import SignalHandlerOptions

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


class StartError(RuntimeError):
    """A node cannot start for a reason other than a parameter value (exit code 1)."""


def configure(node, setup):
    """Run ``node``'s ``setup()``; on a ParameterError log it, destroy the node and re-raise.

    The one error line every node gives for a refused parameter:
    ``bad parameter <name>: <reason>`` on the node's logger (so with its namespace).
    """
    try:
        setup()
    except ParameterError as exc:
        node.get_logger().error(f'bad parameter {exc.name}: {exc.reason}')
        node.destroy_node()
        raise


def _stop_code(nodes):
    for node in nodes:
        hook = getattr(node, 'stop_code', None)
        code = hook() if hook is not None else None
        if code is not None:
            return code
    return None


def spin(nodes, stop=None):
    """Drive ``nodes`` with one EventsExecutor until shutdown, ``stop`` or a node's stop_code.

    Returns the exit code a node's ``stop_code()`` asked for, else None.
    """
    from rclpy.experimental import EventsExecutor
    executor = EventsExecutor()
    for node in nodes:
        executor.add_node(node)
    stop = [] if stop is None else stop
    code = None
    try:
        # rclpy 7.1.6: EventsExecutor.spin() and spin_once() without a timeout never run
        # callbacks; a loop of spin_once(timeout_sec) does.
        while not stop and rclpy.ok():
            try:
                executor.spin_once(timeout_sec=0.1)
            except Exception:  # noqa: B902 - RCLError and others once the context is gone
                if rclpy.ok():
                    raise
                break                # the context went away in the middle of a turn
            code = _stop_code(nodes)
            if code is not None:
                break
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        for node in nodes:
            executor.remove_node(node)
        executor.shutdown(timeout_sec=1.0)
    return code


def _install_handlers(handler):
    for signum in (signal.SIGINT, signal.SIGTERM):
        try:
            signal.signal(signum, handler)
        except ValueError:         # not the main thread: the caller handles signals
            pass


def _finish(nodes):
    code = 0
    for node in nodes:
        hook = getattr(node, 'finish', None)
        if hook is not None:
            code = max(code, hook() or 0)
    return code


def _report(nodes):
    for node in nodes:
        if not hasattr(node, 'exit_report'):
            continue
        report = node.exit_report()
        if report is None:
            continue
        if hasattr(node, 'summary') and rclpy.ok():
            node.get_logger().info(f'exiting: {node.summary(report)}')
        exit_report.write(report)
    for node in nodes:
        if rclpy.ok():
            flush_and_report(node)


def run(factories, args=None, name='node', shutdown_timeout=7.0, teardown_timeout=5.0):
    """Init rclpy, build one node per factory, spin them together; return the exit code.

    Args:
        factories: callables returning a node each (node classes, or lambdas for namespaces).
        args: the command line (None: sys.argv), with its ``--ros-args``.
        name: the program's name in the error line of invalid ROS arguments.
        shutdown_timeout: s allowed for the exit reports and the flush (watchdog, exit 1).
        teardown_timeout: s allowed for destroying the nodes and the context (SIGALRM).

    Returns:
        0 after Ctrl-C / SIGTERM; 2 when a node refused its parameters (it logged the one
        line) or the ROS arguments are invalid; 1 on a StartError or when a node's
        ``stop_code`` or ``finish`` says so (the recorder's write error).

    SIGINT and SIGTERM end the loop through our own handlers, so the context is still up for
    each node's hooks and exit log (module docstring); further signals during the exit are
    ignored, so nothing interrupts a node's ``finish``.

    Two watchdogs dump the Python stacks and end a hung exit: while the nodes log and flush
    their last messages (``shutdown_timeout`` s), with exit code 1, a failure (messages may
    be lost); then while the nodes and the context are destroyed (``teardown_timeout`` s), by
    SIGALRM, which the orchestrator reports as a warning (``teardown_hangs``): tearing Fast
    DDS down can hang (in rmw_destroy_node, in the participant's destruction) after every
    message was flushed. Both together stay within the orchestrator's SIGINT and SIGTERM
    waits (10 s + 3 s).
    """
    stop = []

    def on_signal(signum, frame):
        stop.append(signum)
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # noqa: B902 - bad --ros-args, e.g. an unreadable params file
        print(f'{name}: error: {exc}', file=sys.stderr)
        return 2
    _install_handlers(on_signal)
    nodes = []
    code = 0
    started = False
    try:
        for factory in factories:
            nodes.append(factory())
        started = True
        code = spin(nodes, stop) or 0
    except ParameterError:
        code = 2
    except StartError as exc:
        rclpy.logging.get_logger(name).fatal(str(exc))
        code = 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        try:
            if started:
                code = max(code, _finish(nodes))
                faulthandler.dump_traceback_later(shutdown_timeout, exit=True)
                try:
                    _report(nodes)
                finally:
                    faulthandler.cancel_dump_traceback_later()
        finally:
            # SIGALRM's default action ends the process; faulthandler's handler (chained)
            # dumps the stacks first. Neither needs the GIL, which a call hung in the
            # middleware may hold.
            faulthandler.register(signal.SIGALRM, chain=True)
            signal.setitimer(signal.ITIMER_REAL, teardown_timeout)
            try:
                for node in nodes:
                    node.destroy_node()
                rclpy.try_shutdown()
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0.0)
                faulthandler.unregister(signal.SIGALRM)
        # The exit is decided: a signal from now on is ignored. Python's finalisation resets
        # a Python-level handler to the default, which would turn a clean exit into death by
        # that signal (exit code -2) when a user presses Ctrl-C again.
        _install_handlers(signal.SIG_IGN)
    return code
