"""A small YAML emitter with yaml-cpp's block layout (what rosbag2's metadata.yaml looks like)."""

from __future__ import annotations

import json
import re
from typing import Dict, List

__all__ = ['yaml_list_item', 'yaml_mapping', 'yaml_value']

_PLAIN = re.compile(r'[A-Za-z_/.][A-Za-z0-9_/.\-]*')
_YAML_WORDS = frozenset(('true', 'false', 'yes', 'no', 'on', 'off', 'null', 'y', 'n'))


def _yaml_scalar(value) -> str:
    if value is None:
        return '~'
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, (int, float)):
        return repr(value)
    text = str(value)
    if _PLAIN.fullmatch(text) and text.lower() not in _YAML_WORDS:
        return text
    return json.dumps(text, ensure_ascii=False)


def yaml_list_item(lines: List[str], indent: int) -> List[str]:
    """Turn the lines of a value emitted at ``indent + 2`` into one ``- `` sequence entry."""
    first = ' ' * indent + '- ' + lines[0][indent + 2:]
    return [first] + lines[1:]


def yaml_value(key: str, value, indent: int) -> List[str]:
    """Return the lines of ``key: value`` at ``indent`` (nested values in block style)."""
    pad = ' ' * indent
    if isinstance(value, dict) and value:
        return [f'{pad}{key}:'] + yaml_mapping(value, indent + 2)
    if isinstance(value, (list, tuple)) and value:
        lines = [f'{pad}{key}:']
        for item in value:
            if isinstance(item, dict) and item:
                lines += yaml_list_item(yaml_mapping(item, indent + 4), indent + 2)
            else:
                lines.append(f'{pad}  - {_yaml_scalar(item)}')
        return lines
    if isinstance(value, dict):
        return [f'{pad}{key}: {{}}']
    if isinstance(value, (list, tuple)):
        return [f'{pad}{key}: []']
    return [f'{pad}{key}: {_yaml_scalar(value)}']


def yaml_mapping(mapping: Dict[str, object], indent: int) -> List[str]:
    """Return the lines of every ``key: value`` of ``mapping`` at ``indent``."""
    lines: List[str] = []
    for key, value in mapping.items():
        lines += yaml_value(key, value, indent)
    return lines
