"""ROS_DOMAIN_ID allocation for formation-run: one run per domain on a machine.

A run holds an exclusive ``flock`` on ``LOCK_DIR/domain-<id>.lock`` for its whole life
(:class:`DomainLease`); the kernel drops it when the process ends, however it ends, so a lock
never outlives its run. The lock files live in /dev/shm, the same scope as Fast DDS's
shared-memory transport: one machine, or one ``test/isolated.sh`` namespace.

* ``--domain-id N`` (or an exported ``ROS_DOMAIN_ID``, which is the default when the flag is
  not given, so that tools in the same shell see the run): refused (DomainInUse) when another
  run holds N's lock, or when DDS participants already bind N's discovery ports and a short
  look at the graph (PROBE_WAIT) finds one of them publishing (anything but /rosout and
  /parameter_events): another program drives that domain. Participants that only subscribe
  (``ros2 topic echo``, a plotter, a test's watcher started with the run) are let be; the
  run's graph watch (orchestration.graph_watch) fails the run if any of them publishes on
  its topics later.
* no id given: the first id from a pid-derived start in AUTO_DOMAIN_IDS whose lock can be
  taken and whose ports are free. Two runs starting at the same moment cannot both take one
  id: taking the lock is atomic, and it is taken before the ports are looked at.
"""

import errno
import fcntl
import os
from pathlib import Path
import socket
import tempfile
from typing import List, Mapping, Optional, Tuple

from formation_control.core.interfaces import IGNORED_TOPICS, UNKNOWN_NODE_NAME

MAX_DOMAIN_ID = 232          # highest id whose Fast DDS ports stay below 65535
AUTO_DOMAIN_IDS = range(110, 230)  # derived ids (the test suite uses ids below 110)
LOCK_DIR_NAME = 'formation_control-domains'


class DomainInUse(Exception):
    """The requested domain is taken; the message is one line."""


def lock_dir() -> Path:
    """Return the directory of the lock files (created): /dev/shm, else the temp directory."""
    base = Path('/dev/shm') if os.path.isdir('/dev/shm') and os.access('/dev/shm', os.W_OK) \
        else Path(tempfile.gettempdir())
    path = base / LOCK_DIR_NAME
    try:
        path.mkdir(exist_ok=True)
        os.chmod(path, 0o1777)      # every user's runs lock here (sticky: only their files)
    except OSError:
        pass                        # another user's directory: its mode is theirs
    return path


def ports_in_use(domain_id: int) -> bool:
    """Tell whether a DDS participant of ``domain_id`` seems to run on this host.

    Fast DDS participant p binds its unicast discovery port 7410 + 250 d + 2 p; if one of the
    first few cannot be bound, the domain is taken.

    Args:
        domain_id: the ROS_DOMAIN_ID.

    Returns:
        True if one of those ports is bound already.
    """
    for participant in range(4):
        port = 7410 + 250 * domain_id + 2 * participant
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            try:
                sock.bind(('0.0.0.0', port))
            except OSError:
                return True
    return False


PROBE_WAIT = 3.0     # s to discover a busy domain's publishers (well under 1 s when idle)
PROBE_POLL = 0.1     # s between looks at the graph


def publishers_on(domain_id: int, wait: float = PROBE_WAIT) -> List[Tuple[str, str]]:
    """Return [(topic, node fqn)] of the publishers seen on ``domain_id`` within ``wait`` s.

    Joins the domain with its own rclpy context and node and looks at the graph every
    PROBE_POLL s: it returns as soon as a publisher shows with its node's name (discovery on
    a loaded machine can take well over a second, so a single look after a fixed sleep missed
    them), or what it found after ``wait`` s. /rosout and /parameter_events, which every node
    publishes, do not count.

    Args:
        domain_id: the ROS_DOMAIN_ID to look at.
        wait: the longest look in s.
    """
    import rclpy
    import time
    context = rclpy.Context()
    rclpy.init(args=[], context=context, domain_id=domain_id)
    try:
        node = rclpy.create_node(f'_formation_run_probe_{os.getpid()}', context=context,
                                 start_parameter_services=False, enable_rosout=False)
        try:
            deadline = time.monotonic() + wait
            while True:
                found, named = [], True
                for topic, _ in node.get_topic_names_and_types():
                    if topic in IGNORED_TOPICS:
                        continue
                    for info in node.get_publishers_info_by_topic(topic):
                        found.append((topic,
                                      f'{info.node_namespace.rstrip("/")}/{info.node_name}'))
                        named &= info.node_name != UNKNOWN_NODE_NAME
                # an endpoint can show before its node's name does: wait for the name
                if (found and named) or time.monotonic() >= deadline:
                    return sorted(found)
                time.sleep(PROBE_POLL)
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=context)


class DomainLease:
    """An exclusive hold of one domain id by this process (see the module docstring)."""

    def __init__(self, domain_id: int, fd: Optional[int], source: str) -> None:
        self.domain_id = domain_id
        self.source = source          # '--domain-id', 'ROS_DOMAIN_ID' or 'automatic'
        self._fd = fd

    @classmethod
    def try_take(cls, domain_id: int, source: str, kind: str = 'domain'
                 ) -> Optional['DomainLease']:
        """Return a lease of ``domain_id``, or None when another process holds its lock.

        Args:
            domain_id: the ROS_DOMAIN_ID.
            source: what chose the id, for messages.
            kind: the lock file's prefix: 'domain' for a run; another prefix is another
                lock on the same id (the test suite reserves ids under 'test-domain',
                so that the formation-run it starts on one can still take the run's lock).
        """
        path = lock_dir() / f'{kind}-{domain_id}.lock'
        cloexec = getattr(os, 'O_CLOEXEC', 0)
        writable = True
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | cloexec, 0o666)
        except PermissionError:
            try:    # another user's lock file: flock works on a read-only descriptor too
                fd, writable = os.open(path, os.O_RDONLY | cloexec), False
            except OSError:
                # no lock can be made here: the ports check and the graph watch still apply
                return cls(domain_id, None, source)
        except OSError:
            return cls(domain_id, None, source)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                return None
            raise
        if writable:
            os.ftruncate(fd, 0)
            os.write(fd, f'{os.getpid()}\n'.encode())
        return cls(domain_id, fd, source)

    def release(self) -> None:
        """Give the domain back (also done by the kernel when the process ends)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def _holder_pid(domain_id):
    try:
        text = (lock_dir() / f'domain-{domain_id}.lock').read_text(encoding='ascii').strip()
        return int(text)
    except (OSError, ValueError):
        return None


def acquire(domain_id: Optional[int] = None, environ: Optional[Mapping[str, str]] = None,
            pid: Optional[int] = None) -> 'DomainLease':
    """Return the DomainLease of the run's domain (see the module docstring).

    Args:
        domain_id: ``--domain-id`` (None: not given).
        environ: the environment whose ROS_DOMAIN_ID is the default (os.environ).
        pid: the start of the automatic pick (this process's id).
    Raises:
        DomainInUse: the given domain is taken, or no automatic id is free.
        ValueError: ROS_DOMAIN_ID is not an integer in 0..MAX_DOMAIN_ID.
    """
    environ = os.environ if environ is None else environ
    source = '--domain-id'
    if domain_id is None:
        text = environ.get('ROS_DOMAIN_ID', '').strip()
        if text:
            try:
                domain_id = int(text)
            except ValueError:
                raise ValueError(f'ROS_DOMAIN_ID={text!r} is not an integer') from None
            if not 0 <= domain_id <= MAX_DOMAIN_ID:
                raise ValueError(f'ROS_DOMAIN_ID={domain_id} is not in 0..{MAX_DOMAIN_ID}')
            source = 'ROS_DOMAIN_ID'
    if domain_id is not None:
        lease = DomainLease.try_take(domain_id, source)
        if lease is None:
            holder = _holder_pid(domain_id)
            raise DomainInUse(f'{source} {domain_id} is in use by another formation-run'
                              + (f' (pid {holder})' if holder else '')
                              + '; choose another id or leave it out for a free one')
        if ports_in_use(domain_id):
            try:
                found = publishers_on(domain_id)
            except BaseException:
                lease.release()
                raise
            if found:
                lease.release()
                topic, node = found[0]
                raise DomainInUse(f'{source} {domain_id} is in use: {node} publishes {topic} '
                                  f'there ({len(found)} publisher(s) found); choose another id '
                                  'or leave it out for a free one')
        return lease
    ids = list(AUTO_DOMAIN_IDS)
    start = (os.getpid() if pid is None else pid) % len(ids)
    for k in range(len(ids)):
        candidate = ids[(start + k) % len(ids)]
        lease = DomainLease.try_take(candidate, 'automatic')
        if lease is None:
            continue
        if ports_in_use(candidate):
            lease.release()
            continue
        return lease
    raise DomainInUse(f'no free ROS_DOMAIN_ID in {ids[0]}..{ids[-1]}: each is held by another '
                      'run or has DDS participants')
