"""Resource limits on input files and names, checked before anything starts.

A scenario file is read with :func:`read_limited_text` (a regular file of at most
``MAX_SCENARIO_BYTES``: not ``/dev/zero``, a FIFO or a 50 MB file) and parsed with a loader that
stops at ``MAX_YAML_ALIASES`` aliases (an "alias bomb" of 2.9 KB expands to billions of nodes
and hung the parser's later steps for minutes). Robot names must be ROS names
(:func:`check_robot_name`), the scenario's name must be one path component
(:func:`check_run_name`): it names the run directory under ``--out``.

Every check raises :class:`InputLimitError` with one line; the callers add the file or key.
"""

import errno
import os
import re
import stat

import yaml

# The shipped scenarios are < 4 KB (10 followers); the pure-Python YAML parser takes 6.7 s
# for 1 MB on the 2-core development machine, so a quarter of that stays under 2 s.
MAX_SCENARIO_BYTES = 256 * 1024
MAX_YAML_ALIASES = 100             # the shipped scenarios use none
MAX_YAML_NODES = 200_000           # nodes after expanding the aliases (a 256 KB file: < 100k)
MAX_ROBOT_NAME = 40                # keeps '/<robot>/formation/disturbance_estimate' short
MAX_RUN_NAME = 64

# A ROS 2 name token (rcl's validation): ASCII letters, digits and '_', not starting with a
# digit, no '__'. A leading '_' is legal but hides the topics (the recorder skips hidden
# topics, ros2 topic list too), so it is refused here.
_ROBOT_NAME = re.compile(r'[A-Za-z][A-Za-z0-9_]*')
_RUN_NAME = re.compile(r'[A-Za-z0-9][A-Za-z0-9_.+-]*')

_KINDS = ((stat.S_ISDIR, 'a directory'), (stat.S_ISCHR, 'a character device'),
          (stat.S_ISBLK, 'a block device'), (stat.S_ISFIFO, 'a FIFO'),
          (stat.S_ISSOCK, 'a socket'))


class InputLimitError(ValueError):
    """An input exceeds a limit or is not what it must be (one line)."""


def read_limited_text(path, limit=MAX_SCENARIO_BYTES):
    """Return the UTF-8 text of the regular file ``path`` of at most ``limit`` bytes.

    Opened non-blocking (a FIFO without a writer must not hang the open) and checked with
    fstat on the open descriptor; at most ``limit + 1`` bytes are read, so a file that grows
    (or lies about its size, as /proc files do) cannot make it read more.

    Raises:
        InputLimitError: not a regular file, or larger than ``limit``.
        OSError: it cannot be opened or read.
        UnicodeDecodeError: it is not UTF-8.
    """
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, 'O_CLOEXEC', 0))
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            kind = next((name for test, name in _KINDS if test(info.st_mode)),
                        'not a regular file')
            raise InputLimitError(f'is {kind}, not a regular file')
        if info.st_size > limit:
            raise InputLimitError(f'is {info.st_size} bytes, more than the limit of {limit} '
                                  'bytes for a scenario file')
        chunks, size = [], 0
        while size <= limit:
            try:
                chunk = os.read(fd, limit + 1 - size)
            except BlockingIOError:     # O_NONBLOCK on a regular file never blocks
                raise OSError(errno.EAGAIN, 'read would block') from None
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
        if size > limit:
            raise InputLimitError(f'is more than the limit of {limit} bytes for a scenario file')
    finally:
        os.close(fd)
    return b''.join(chunks).decode('utf-8')


class AliasLimitMixin:
    """For a yaml Loader: refuse more than ``max_aliases`` aliases or ``max_nodes`` nodes.

    Counted while composing, before anything is constructed. The composed graph shares the
    aliased nodes, so composing stays cheap; what is bounded is the size the document has once
    the aliases are expanded (each node counts 1 plus its children, an alias the size of its
    anchor), which is what later steps (deep copies, error messages) pay for.
    """

    max_aliases = MAX_YAML_ALIASES
    max_nodes = MAX_YAML_NODES

    def compose_node(self, parent, index):
        sizes = self.__dict__.setdefault('_expanded_sizes', {})
        alias = self.check_event(yaml.AliasEvent)
        if alias:
            self._aliases = getattr(self, '_aliases', 0) + 1
            if self._aliases > self.max_aliases:
                mark = self.peek_event().start_mark
                raise InputLimitError(f'more than {self.max_aliases} YAML aliases (*name), at '
                                      f'line {mark.line + 1}: refused (aliases can expand '
                                      'exponentially)')
        mark = self.peek_event().start_mark
        node = super().compose_node(parent, index)
        if not alias:
            if isinstance(node, yaml.SequenceNode):
                size = 1 + sum(sizes.get(id(child), 1) for child in node.value)
            elif isinstance(node, yaml.MappingNode):
                size = 1 + sum(sizes.get(id(k), 1) + sizes.get(id(v), 1)
                               for k, v in node.value)
            else:
                size = 1
            sizes[id(node)] = size
            if size > self.max_nodes:
                raise InputLimitError(f'the YAML node at line {mark.line + 1} expands to '
                                      f'{size} nodes (its aliases expanded), more than the '
                                      f'limit of {self.max_nodes}')
        return node


def _shown(name, limit=40):
    """Return ``repr(name)`` cut to ``limit`` characters (a 300-character name in one line)."""
    text = repr(name)
    return text if len(text) <= limit else text[:limit - 4] + "...'"


def check_robot_name(name):
    """Raise InputLimitError unless ``name`` is a ROS 2 name token of at most 40 characters.

    The name becomes a namespace (``/<robot>/odom``): non-ASCII letters (``робот2``), a NUL, a
    leading digit or ``__`` are invalid ROS names and would only fail once the nodes start; a
    leading ``_`` makes the topics hidden.
    """
    if not isinstance(name, str):
        raise InputLimitError(f'robot names must be strings, got {_shown(name)}')
    if len(name) > MAX_ROBOT_NAME:
        raise InputLimitError(f'robot name {_shown(name)} is {len(name)} characters, more than '
                              f'{MAX_ROBOT_NAME}')
    if not _ROBOT_NAME.fullmatch(name) or '__' in name:
        raise InputLimitError(
            f'robot name {_shown(name)} is not a ROS name (ASCII letters, digits and single '
            "'_', starting with a letter, like robot1): it becomes the robots' namespace")


def check_run_name(name):
    """Raise InputLimitError unless ``name`` is a safe single path component (the run's name).

    formation-run creates ``--out/<name>-<mode>-<time>``: a ``/``, ``..`` or NUL would put the
    run elsewhere (``name: ../x``) or fail late.
    """
    if not isinstance(name, str) or not name:
        raise InputLimitError(f'must be a non-empty string, got {_shown(name)}')
    if len(name) > MAX_RUN_NAME or not _RUN_NAME.fullmatch(name) or '..' in name:
        raise InputLimitError(
            f'{_shown(name)} is not a plain file name (ASCII letters, digits, and "_.+-", '
            f'at most {MAX_RUN_NAME} characters, no "..", starting with a letter or digit): '
            'it names the run directory under --out')
