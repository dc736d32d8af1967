"""Message classes and CDR deserialization (imports rclpy only when a message is deserialized)."""

from __future__ import annotations

import functools
import importlib
from typing import Any

from formation_control.bag.definitions import split_type

__all__ = ['deserialize', 'get_message_class']


@functools.lru_cache(maxsize=None)
def get_message_class(type_name: str) -> type:
    """Return the Python message class of ``pkg/msg/Type`` (rosidl_runtime_py if installed)."""
    try:
        from rosidl_runtime_py.utilities import get_message
    except ImportError:
        package, namespace, name = split_type(type_name)
        try:
            return getattr(importlib.import_module(f'{package}.{namespace}'), name)
        except (ImportError, AttributeError):
            raise LookupError(f'message type {type_name} is not installed') from None
    return get_message(type_name)


def deserialize(raw: bytes, type_name: str) -> Any:
    """Deserialize CDR bytes of a ``pkg/msg/Type`` message into its Python message object."""
    from rclpy.serialization import deserialize_message
    return deserialize_message(raw, get_message_class(type_name))
