"""ROS_DOMAIN_IDs for the tests: one per test, never shared with another test session.

Each id is reserved with a DomainLease of kind ``test-domain`` (formation_control.orchestration
.domains: a flock in /dev/shm, dropped by the kernel when the session ends however it ends),
held for the test's duration. The reservation is a different lock from a run's (kind
``domain``), so a formation-run the test starts with ``--domain-id`` takes the run lock of the
same id as usual: the test keeps its id the whole time (no window in which another session
could take it), and the run's own checks (a second run on the id is refused) stay as they are.

Ids come from TEST_DOMAIN_IDS, below formation-run's automatic pick (AUTO_DOMAIN_IDS); an id
whose run lock is held or whose discovery ports are bound (a process of an earlier test still
exiting, or another program) is passed over. The pool hands ids out in turn from a start
derived from the process id, so consecutive tests do not reuse one id at once.
"""

import contextlib
import os

from formation_control.orchestration import domains

TEST_DOMAIN_IDS = range(1, domains.AUTO_DOMAIN_IDS.start)
KIND = 'test-domain'


class DomainPool:
    """Reservations of ids in TEST_DOMAIN_IDS for this test session."""

    def __init__(self, ids=TEST_DOMAIN_IDS):
        self.ids = list(ids)
        self.next = os.getpid() % len(self.ids)

    def take(self):
        """Return a DomainLease (kind 'test-domain') of a free id; release it when done."""
        for _ in range(len(self.ids)):
            candidate = self.ids[self.next]
            self.next = (self.next + 1) % len(self.ids)
            lease = domains.DomainLease.try_take(candidate, 'test', kind=KIND)
            if lease is None:
                continue                       # another test session holds it
            run = domains.DomainLease.try_take(candidate, 'test')
            if run is None or domains.ports_in_use(candidate):
                lease.release()                # a run or some other participant is on it
                if run is not None:
                    run.release()
                continue
            run.release()
            return lease
        raise RuntimeError(f'no free ROS_DOMAIN_ID in {self.ids[0]}..{self.ids[-1]} '
                           'for the tests')

    @contextlib.contextmanager
    def lease(self):
        """Hold one id for the block; yield it."""
        held = self.take()
        try:
            yield held.domain_id
        finally:
            held.release()
