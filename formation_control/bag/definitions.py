"""Message definitions and RIHS01 type hashes, from the interface files message packages ship."""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path
import re
import sys
from typing import List, Tuple

__all__ = ['message_definition', 'share_directory', 'split_type', 'type_description_hash']


def split_type(type_name: str) -> Tuple[str, str, str]:
    """Split ``pkg/msg/Type`` or ``pkg/Type`` into (pkg, 'msg', 'Type')."""
    parts = type_name.strip().split('/')
    if len(parts) == 2:
        return parts[0], 'msg', parts[1]
    if len(parts) == 3 and all(parts):
        return parts[0], parts[1], parts[2]
    raise ValueError(f"'{type_name}' is not a ROS interface type name (pkg/msg/Type)")


@functools.lru_cache(maxsize=None)
def share_directory(package: str) -> Path:
    """Return the share directory of an installed ROS package.

    Asks ``ament_index_python`` first, then looks in ``<prefix>/share/<package>`` for the
    prefixes in ``AMENT_PREFIX_PATH``, the running Python's prefix and ``VIRTUAL_ENV`` (the
    PyPI wheels install the interface files there and set no ``AMENT_PREFIX_PATH``).
    """
    try:
        from ament_index_python.packages import get_package_share_directory
        return Path(get_package_share_directory(package))
    except Exception:  # not installed, no AMENT_PREFIX_PATH, package not in the index
        pass
    prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    prefixes += [sys.prefix, os.environ.get('VIRTUAL_ENV', ''), sys.base_prefix]
    for prefix in prefixes:
        if prefix and (Path(prefix) / 'share' / package).is_dir():
            return Path(prefix) / 'share' / package
    raise LookupError(f"ROS package '{package}' not found (no share/{package} directory)")


_PRIMITIVES = frozenset((
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16', 'int32',
    'uint32', 'int64', 'uint64', 'string', 'wstring'))
# The field-type pattern rosbag2's MCAP storage uses to find a .msg file's dependencies.
_MSG_FIELD_TYPE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_IDL_INCLUDE = re.compile(r'(?:^|\n)#include\s+(?:"|<)([a-zA-Z0-9_/]+)\.idl(?:"|>)')
_DEFINITION_RULE = '=' * 80 + '\n'


def _msg_dependencies(text: str, package: str) -> List[str]:
    deps = set()
    for match in _MSG_FIELD_TYPE.finditer(text):
        name = match.group(1)
        if name in _PRIMITIVES:
            continue
        deps.add(name if '/' in name else f'{package}/{name}')
    return sorted(deps)


def _interface_file(type_name: str, extension: str) -> Path:
    package, namespace, name = split_type(type_name)
    path = share_directory(package) / namespace / f'{name}{extension}'
    if not path.is_file():
        raise LookupError(f'no {extension} file for {type_name} ({path})')
    return path


def _full_text(root: str, extension: str) -> str:
    """Concatenate a definition with its dependencies, depth first, as rosbag2 does."""
    seen = set()
    tag = 'MSG' if extension == '.msg' else 'IDL'

    def append(type_name: str, depth: int) -> str:
        if depth <= 0:
            raise LookupError(f'definition of {root} nests too deep')
        text = _interface_file(type_name, extension).read_text(encoding='utf-8')
        if extension == '.msg':
            deps = _msg_dependencies(text, split_type(type_name)[0])
        else:
            deps = sorted(set(_IDL_INCLUDE.findall(text)))
        for dep in deps:
            if dep not in seen:
                seen.add(dep)
                text += '\n' + _DEFINITION_RULE + f'{tag}: {dep}\n' + append(dep, depth - 1)
        return text

    if extension == '.msg':
        return append(root, 50)
    return _DEFINITION_RULE + f'IDL: {root}\n' + append(root, 50)


@functools.lru_cache(maxsize=None)
def message_definition(type_name: str) -> Tuple[str, str]:
    """Return ``(schema_encoding, text)`` of a message type, as rosbag2 stores it in MCAP.

    The text is the type's ``.msg`` file followed by every (recursive) dependency, each
    introduced by a line of 80 ``=`` and ``MSG: pkg/Type``; encoding ``ros2msg``. Without a
    ``.msg`` file the ``.idl`` files are used (``ros2idl``). Raises LookupError if neither is
    installed.
    """
    package, namespace, name = split_type(type_name)
    root = f'{package}/{namespace}/{name}'
    try:
        return 'ros2msg', _full_text(f'{package}/{name}' if namespace == 'msg' else root, '.msg')
    except LookupError:
        return 'ros2idl', _full_text(root, '.idl')


@functools.lru_cache(maxsize=None)
def type_description_hash(type_name: str) -> str:
    """Return the RIHS01 type hash of a message type from its shipped ``.json`` description.

    Returns '' when the description is not installed.
    """
    package, namespace, name = split_type(type_name)
    full = f'{package}/{namespace}/{name}'
    try:
        data = json.loads(_interface_file(full, '.json').read_text(encoding='utf-8'))
    except (LookupError, ValueError, OSError):
        return ''
    for entry in data.get('type_hashes', []):
        if entry.get('type_name') == full:
            return entry.get('hash_string', '')
    return ''


# --------------------------------------------------------------------------------------------
# QoS profiles as rosbag2 (metadata version 9) writes them.
