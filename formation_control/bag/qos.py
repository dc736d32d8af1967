"""Offered QoS profiles as rosbag2 (metadata version 9) writes them: dicts and YAML text."""

from __future__ import annotations

from typing import Dict, List, Sequence, Union

import yaml

from formation_control.bag.yaml_block import yaml_list_item, yaml_mapping

__all__ = ['INFINITE_DURATION_NS', 'parse_qos_profiles', 'qos_profile', 'qos_profiles_yaml']

INFINITE_DURATION_NS = 0x7FFFFFFFFFFFFFFF  # RMW_DURATION_INFINITE
_QOS_KEYS = ('history', 'depth', 'reliability', 'durability', 'deadline', 'lifespan',
             'liveliness', 'liveliness_lease_duration', 'avoid_ros_namespace_conventions')
_QOS_TIMES = ('deadline', 'lifespan', 'liveliness_lease_duration')


def _duration(value) -> Dict[str, int]:
    if value is None:
        value = INFINITE_DURATION_NS
    if isinstance(value, dict):
        return {'sec': int(value['sec']), 'nsec': int(value['nsec'])}
    return {'sec': int(value) // 1_000_000_000, 'nsec': int(value) % 1_000_000_000}


def qos_profile(history: str = 'unknown', depth: int = 0, reliability: str = 'reliable',
                durability: str = 'volatile', deadline=None, lifespan=None,
                liveliness: str = 'automatic', liveliness_lease_duration=None,
                avoid_ros_namespace_conventions: bool = False) -> Dict[str, object]:
    """Return one offered-QoS entry in rosbag2's layout (policy names as rmw spells them).

    The defaults are what a publisher with the default reliable, volatile QoS reports through
    the graph (history is not part of what a publisher offers: ``unknown``, depth 0).

    Args:
        history, reliability, durability, liveliness: policy names ('keep_last', 'reliable',
            'transient_local', 'automatic', ...).
        depth: history depth (messages).
        deadline, lifespan, liveliness_lease_duration: durations in ns (None: infinite) or
            ``{'sec': s, 'nsec': ns}``.
        avoid_ros_namespace_conventions: as the rmw QoS field.

    Returns:
        {field: value}, durations as {'sec', 'nsec'}.
    """
    return {
        'history': str(history), 'depth': int(depth), 'reliability': str(reliability),
        'durability': str(durability), 'deadline': _duration(deadline),
        'lifespan': _duration(lifespan), 'liveliness': str(liveliness),
        'liveliness_lease_duration': _duration(liveliness_lease_duration),
        'avoid_ros_namespace_conventions': bool(avoid_ros_namespace_conventions),
    }


def qos_profiles_yaml(profiles: Sequence[Dict[str, object]]) -> str:
    """Serialize offered QoS profiles to ``offered_qos_profiles`` YAML text.

    The layout is rosbag2's (yaml-cpp block style), as it stores the text in MCAP channel
    metadata.
    """
    if not profiles:
        return '[]'
    lines: List[str] = []
    for raw in profiles:
        profile = qos_profile(**{k: raw[k] for k in _QOS_KEYS if k in raw})
        lines += yaml_list_item(yaml_mapping(profile, 2), 0)
    return '\n'.join(lines)


def parse_qos_profiles(text: Union[str, List[Dict[str, object]], None]
                       ) -> List[Dict[str, object]]:
    """Parse ``offered_qos_profiles`` (YAML text or an already parsed list) to a list of dicts.

    Anything unparsable gives an empty list.
    """
    if isinstance(text, list):
        return text
    if not text:
        return []
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        return []
    return value if isinstance(value, list) else []
