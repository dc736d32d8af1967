"""rosbag2's ``metadata.yaml`` (version 9, MCAP storage): building, writing and reading it."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Dict, Iterable, List, Mapping, Optional, Tuple

import yaml

from formation_control.bag.errors import BagError
from formation_control.bag.qos import parse_qos_profiles
from formation_control.bag.yaml_block import yaml_mapping, yaml_value

__all__ = ['METADATA_FILE', 'METADATA_VERSION', 'ROS_DISTRO', 'bagfile_information',
           'read_metadata', 'serialized_metadata', 'write_metadata']

ROS_DISTRO = 'jazzy'
METADATA_VERSION = 9
METADATA_FILE = 'metadata.yaml'


def bagfile_information(mcap_name: str, topics: Iterable, counts: Mapping[int, int],
                        start: Optional[int], end: Optional[int]) -> Dict[str, object]:
    """Return the ``rosbag2_bagfile_information`` mapping of a one-file MCAP bag.

    Args:
        mcap_name: the MCAP file's name, relative to the bag directory.
        topics: per topic an object with ``channel_id``, ``name``, ``type``, ``qos_yaml`` and
            ``type_hash``, in the order the topics were added.
        counts: messages per channel id that reached the file.
        start: earliest log time in ns (None: no message).
        end: latest log time in ns.

    Returns:
        The mapping, in the key order rosbag2 writes.
    """
    start_ns = start or 0
    duration = (end - start) if start is not None else 0
    total = sum(counts.values())
    entries = [{
        'topic_metadata': {
            'name': t.name, 'type': t.type, 'serialization_format': 'cdr',
            'offered_qos_profiles': parse_qos_profiles(t.qos_yaml),
            'type_description_hash': t.type_hash,
        },
        'message_count': counts.get(t.channel_id, 0),
    } for t in topics]
    return {
        'version': METADATA_VERSION,
        'storage_identifier': 'mcap',
        'duration': {'nanoseconds': duration},
        'starting_time': {'nanoseconds_since_epoch': start_ns},
        'message_count': total,
        'topics_with_message_count': entries,
        'compression_format': '',
        'compression_mode': '',
        'relative_file_paths': [mcap_name],
        'files': [{
            'path': mcap_name,
            'starting_time': {'nanoseconds_since_epoch': start_ns},
            'duration': {'nanoseconds': duration},
            'message_count': total,
        }],
        'custom_data': None,
        'ros_distro': ROS_DISTRO,
    }


def serialized_metadata(info: Dict[str, object]) -> str:
    """Return ``info`` as the text of the MCAP ``rosbag2`` metadata record (no top-level key)."""
    return '\n'.join(yaml_mapping(info, 0)) + '\n'


def write_metadata(directory: Path, info: Dict[str, object]) -> None:
    """Write ``<directory>/metadata.yaml`` atomically (a temporary file, then a rename)."""
    text = '\n'.join(yaml_value('rosbag2_bagfile_information', info, 0)) + '\n'
    tmp = directory / (METADATA_FILE + '.tmp')
    try:
        tmp.write_text(text, encoding='utf-8')
        os.replace(tmp, directory / METADATA_FILE)
    except OSError:
        tmp.unlink(missing_ok=True)     # no stray .tmp on a full disk
        raise


def read_metadata(directory: Path) -> Tuple[dict, List[Path]]:
    """Read a bag directory's metadata.yaml.

    Args:
        directory: the bag directory; ``<directory>/metadata.yaml`` must exist.

    Returns:
        The ``rosbag2_bagfile_information`` mapping and the paths of the files it lists.

    Raises:
        BagError: not a rosbag2 metadata file, a storage other than MCAP, rosbag2 file or
            message compression, or a listed file missing.
    """
    meta_path = directory / METADATA_FILE
    try:
        info = yaml.safe_load(meta_path.read_text(encoding='utf-8'))
        info = info['rosbag2_bagfile_information']
        names = [str(name) for name in info['relative_file_paths']]
    except (yaml.YAMLError, KeyError, TypeError, UnicodeDecodeError) as exc:
        raise BagError(f"'{meta_path}' is not a rosbag2 metadata file ({exc})") from None
    if info.get('storage_identifier', 'mcap') != 'mcap':
        raise BagError(f"'{directory}' uses storage '{info['storage_identifier']}'; "
                       'only MCAP bags are supported')
    if info.get('compression_mode'):
        raise BagError(f"'{directory}' uses rosbag2 {info['compression_mode']} "
                       'compression, which is not supported')
    files = [directory / Path(name).name for name in names]
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        raise BagError(f"bag files listed in '{meta_path}' are missing: " + ', '.join(missing))
    return info, files
