"""SIGINT and SIGTERM while formation-run stops its nodes: the bag comes first.

During the shutdown the first SIGINT/SIGTERM is only noted (a user pressing Ctrl-C again while
the run is already stopping must not kill the recorder before it has finished the bag); the
second escalates: KeyboardInterrupt, after which formation-run SIGKILLs every node at once.
Counted from the start of the shutdown, so after a Ctrl-C that interrupted the run, it is the
third Ctrl-C that kills.
"""

import signal
from typing import Callable

SIGNALS = (signal.SIGINT, signal.SIGTERM)
ESCALATE_AT = 2


class ShutdownSignals:
    """Context manager: note the first SIGINT/SIGTERM, raise KeyboardInterrupt on the second."""

    def __init__(self, say: Callable[[str], None], escalate_at: int = ESCALATE_AT) -> None:
        self.say = say
        self.escalate_at = escalate_at
        self.count = 0
        self._previous = {}

    def _on_signal(self, signum, frame):
        self.count += 1
        name = signal.Signals(signum).name
        if self.count == self.escalate_at:
            raise KeyboardInterrupt(name)
        if self.count > self.escalate_at:
            return      # already killing: a KeyboardInterrupt now would skip the cleanup
        self.say(f'{name}: already stopping, the nodes are flushing and the recorder is '
                 'finishing the bag; send it once more to kill every node now (the bag may '
                 'then lack its summary)')

    def __enter__(self):
        for signum in SIGNALS:
            try:
                self._previous[signum] = signal.signal(signum, self._on_signal)
            except ValueError:      # not the main thread: leave the handlers alone
                pass
        return self

    def __exit__(self, *exc):
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        return False
