"""The CPU scheduling priority (niceness) of a run's node processes, and what was applied.

Realtime: the control loop (simulator, leaders, followers, recorder) must get the CPU before
batch load on the same machine, as ROS 2's real-time guidance asks of a control loop's
executor threads. formation-run starts those nodes at niceness ``REALTIME_NICENESS`` (−10:
under the Linux CFS a nice −10 thread weighs 9548 against 1024 at nice 0, about 9 times the
CPU share of a busy loop). It stays SCHED_OTHER on purpose: a node that spins at SCHED_FIFO
starves the whole machine, at nice −10 the machine goes on. The niceness is set in the child
before exec, so every thread the node creates later (the DDS threads, the executor's) inherits
it. Lockstep needs no priority for the loop (the simulator waits for every node); only its
recorder is raised, so that it keeps up with the loop (``RECORDER_NICENESS``).

Without CAP_SYS_NICE a process may lower its niceness only to ``20 - RLIMIT_NICE``; a node
then runs at the lowest niceness allowed (usually its parent's), and ``shortfall`` gives the
one line formation-run prints about it.
"""

import os
import resource

REALTIME_NICENESS = -10
RECORDER_NICENESS = -10
RAISED_ROLES = ('sim', 'leader', 'follower', 'recorder')     # the closed loop and its bag


def target_niceness(role, mode, enabled=True):
    """Return the niceness a node of ``role`` should run at, or None (its parent's).

    Args:
        role: the node's role (``sim``, ``leader``, ``follower``, ``recorder``, ...).
        mode: ``realtime`` or ``lockstep``.
        enabled: False (``--no-priority``) leaves every node at its parent's niceness.

    Returns:
        The absolute niceness (−20..19), or None for no change.
    """
    if not enabled or role not in RAISED_ROLES:
        return None
    if mode == 'realtime':
        return REALTIME_NICENESS
    return RECORDER_NICENESS if role == 'recorder' else None


def lowest_permitted():
    """Return the lowest niceness this process may set without CAP_SYS_NICE: 20 − RLIMIT_NICE."""
    soft, _ = resource.getrlimit(resource.RLIMIT_NICE)
    if soft == resource.RLIM_INFINITY:
        return -20
    return 20 - min(int(soft), 40)


def apply(target):
    """Set this process's niceness to ``target`` or, if refused, as near to it as permitted.

    Runs in the child between fork and exec, so it never raises: a refused change leaves the
    niceness as it was (the parent reads the niceness the child really got, ``niceness_of``).
    Never raises the niceness (never lowers the priority) above the current one.
    """
    if target is None:
        return
    try:
        current = os.getpriority(os.PRIO_PROCESS, 0)
        if target >= current:
            return
        try:
            os.setpriority(os.PRIO_PROCESS, 0, target)
        except PermissionError:       # no CAP_SYS_NICE: as low as RLIMIT_NICE allows
            nearest = max(lowest_permitted(), target)
            if nearest < current:
                os.setpriority(os.PRIO_PROCESS, 0, nearest)
    except OSError:                   # refused: the niceness stays what it was
        return


def niceness_of(pid):
    """Return the niceness of process ``pid`` (its main thread) from /proc, None if gone.

    Field 19 of /proc/<pid>/stat; the fields are counted after the command name's ')'.
    """
    try:
        with open(f'/proc/{pid}/stat', 'rb') as stream:
            fields = stream.read().rsplit(b')', 1)[1].split()
        return int(fields[16])
    except (OSError, IndexError, ValueError):
        return None


def applied(procs):
    """Return {label: niceness} of the started ``procs`` (NodeProcess), read from /proc."""
    return {proc.label: niceness_of(proc.pid) for proc in procs if proc.pid is not None}


def shortfall(procs, got):
    """Return one line when some node runs at a higher niceness than asked, else None.

    Args:
        procs: the run's NodeProcess objects (``niceness``: the target, or None).
        got: {label: niceness} as ``applied`` read it.
    """
    short = [proc for proc in procs if proc.niceness is not None
             and got.get(proc.label) is not None and got[proc.label] > proc.niceness]
    if not short:
        return None
    target = min(proc.niceness for proc in short)
    levels = sorted({got[proc.label] for proc in short})
    soft, _ = resource.getrlimit(resource.RLIMIT_NICE)
    limit = 'unlimited' if soft == resource.RLIM_INFINITY else str(soft)
    return (f'warning: cannot raise the CPU priority of {len(short)} of the run\'s nodes to '
            f'niceness {target} (no CAP_SYS_NICE, RLIMIT_NICE {limit}): they run at niceness '
            f'{", ".join(map(str, levels))}; allow it (RLIMIT_NICE 30, e.g. in '
            '/etc/security/limits.conf) or pass --no-priority')


def describe(got):
    """Return the summary's line: each niceness with its nodes (counted when more than 3).

    E.g. ``node niceness: -10 (12 nodes), 0 (unicycle_sim)``; None when nothing was read.
    """
    levels = {}
    for label, nice in got.items():
        if nice is not None:
            levels.setdefault(nice, []).append(label)
    if not levels:
        return None
    parts = [f'{nice} ({", ".join(labels) if len(labels) <= 3 else f"{len(labels)} nodes"})'
             for nice, labels in sorted(levels.items())]
    return 'node niceness: ' + ', '.join(parts)
