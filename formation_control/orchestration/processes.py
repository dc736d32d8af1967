"""The run's node processes: start (own session, niceness), logs, stop and kill."""

import datetime
import os
from pathlib import Path
import signal
import subprocess
import time
from typing import Iterable, Mapping, Optional, Sequence, TYPE_CHECKING, Union

if TYPE_CHECKING:
    from formation_control.formation.node_params import NodeSpec

from formation_control.orchestration import priority


STOP_TIMEOUTS = (10.0, 3.0, 2.0)          # SIGINT (nodes flush up to 5 s), SIGTERM, SIGKILL waits


LOG_TAIL_LINES = 15


def describe_exit(code: Optional[int]) -> str:
    """Return 'exit code N' or 'killed by SIGxxx' for a Popen return code."""
    if code is None:
        return 'still running'
    if code < 0:
        try:
            return f'killed by {signal.Signals(-code).name}'
        except ValueError:
            return f'killed by signal {-code}'
    return f'exit code {code}'


def log_tail(path: Union[str, Path], lines: int = LOG_TAIL_LINES) -> str:
    """Return the last ``lines`` lines of a log file ('' if unreadable)."""
    try:
        with open(path, 'rb') as stream:
            stream.seek(0, os.SEEK_END)
            size = stream.tell()
            stream.seek(max(0, size - 16384))
            text = stream.read().decode('utf-8', 'replace')
    except OSError:
        return ''
    return '\n'.join(text.splitlines()[-lines:])


class NodeProcess:
    """One node's process (and process group): start, watch, signal, stop."""

    def __init__(self, spec: 'NodeSpec', command: Sequence[str], log_path: Union[str, Path],
                 env: Mapping[str, str], cwd: Union[str, Path]) -> None:
        self.spec = spec
        self.command = command
        self.log_path = Path(log_path)
        self.env = env
        self.cwd = cwd
        self.popen = None
        self.starts = 0
        self.respawn_at = None     # monotonic time of a pending respawn
        self.stop_code = None      # exit code of the final stop
        self.stop_signal = None    # strongest signal the final stop needed
        self.niceness = None       # niceness to start at (priority.apply), None: the parent's

    @property
    def label(self) -> str:
        """Name of this node's params and log files (the spec's label)."""
        return self.spec.label

    def start(self) -> None:
        """Start (or restart) the process in its own session, logging to its log file."""
        self.starts += 1
        with open(self.log_path, 'ab') as log:
            stamp = datetime.datetime.now().isoformat(timespec='seconds')
            what = 'started' if self.starts == 1 else f'respawned ({self.starts - 1})'
            log.write(f'# formation-run: {what} at {stamp}: '
                      f'{" ".join(self.command)}\n'.encode())
            log.flush()
            self.popen = subprocess.Popen(self.command, stdout=log, stderr=subprocess.STDOUT,
                                          stdin=subprocess.DEVNULL, env=self.env, cwd=self.cwd,
                                          start_new_session=True,
                                          preexec_fn=_child_setup(self.niceness))
        self.respawn_at = None

    @property
    def pid(self) -> Optional[int]:
        """The current process id, or None before the start."""
        return self.popen.pid if self.popen is not None else None

    def poll(self) -> Optional[int]:
        """Return the exit code of the current process, or None while it runs."""
        return None if self.popen is None else self.popen.poll()

    def group_alive(self) -> bool:
        """Tell whether any process of the node's process group is still alive."""
        if self.popen is None:
            return False
        self.popen.poll()
        try:
            os.killpg(self.popen.pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True

    def signal(self, sig: int) -> None:
        """Send ``sig`` to the node's process group (ignored if it is gone)."""
        if self.popen is None:
            return
        try:
            os.killpg(self.popen.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def tail(self) -> str:
        """Return the last lines of the node's log (log_tail)."""
        return log_tail(self.log_path)

    def cpu_ticks(self) -> int:
        """Return the process's CPU time (user + system, all threads) in clock ticks."""
        try:
            with open(f'/proc/{self.popen.pid}/stat', 'rb') as stream:
                fields = stream.read().rsplit(b')', 1)[1].split()
        except (OSError, AttributeError, IndexError):
            return None
        return int(fields[11]) + int(fields[12])


def _child_setup(niceness):
    """Return what the child runs before exec: the parent-death signal and its niceness.

    PR_SET_PDEATHSIG (Linux, best effort): the child gets SIGTERM if the orchestrator dies,
    so even a SIGKILLed orchestrator leaves no node behind (SIGTERM stops a node cleanly).
    A niceness the user may not set is skipped (priority.apply: as near as permitted).
    """
    def setup():
        try:
            import ctypes
            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))
        except (OSError, AttributeError):
            pass
        priority.apply(niceness)
    return setup


def stop_processes(procs: Iterable['NodeProcess'],
                   timeouts: Sequence[float] = STOP_TIMEOUTS) -> None:
    """Stop ``procs`` together: SIGINT, then SIGTERM, then SIGKILL, each after a timeout."""
    procs = [p for p in procs if p.popen is not None]
    for sig, timeout in zip((signal.SIGINT, signal.SIGTERM, signal.SIGKILL), timeouts):
        alive = [p for p in procs if p.group_alive()]
        if not alive:
            break
        for proc in alive:
            proc.signal(sig)
            proc.stop_signal = sig
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and any(p.group_alive() for p in alive):
            time.sleep(0.02)
    for proc in procs:
        try:
            proc.popen.wait(timeout=1.0)
        except subprocess.TimeoutExpired:
            pass
        proc.stop_code = proc.popen.returncode


def kill_all(procs: Iterable['NodeProcess']) -> None:
    """SIGKILL every process group of ``procs`` that is still alive and reap the leaders."""
    for proc in procs:
        if proc.group_alive():
            proc.signal(signal.SIGKILL)
    for proc in procs:
        if proc.popen is not None:
            try:
                proc.popen.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                pass
