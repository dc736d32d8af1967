"""How a formation run ends: its exit codes, a bad command line or scenario, a failed run."""


PROG = 'formation-run'   # the command's name in its messages
# its exit codes (doc/formation_run.md)
EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
EXIT_UNSAFE = 3      # a robot fault or non-finite state, a collision, a braking follower


class UsageError(Exception):
    """A bad command line or scenario: one line on stderr, exit code 2, nothing started."""


class RunError(Exception):
    """The run failed; the message says what happened (it may span several lines)."""
