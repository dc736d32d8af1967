"""What ``ros2 bag info`` shows about a bag (formation-analyze info), as a dict and as text."""

from pathlib import Path
import struct
import time
from typing import Any, Dict, Union

from formation_control.analysis.loading import UsageError
from formation_control.analysis.runs import bag_problems, NS_PER_S
from formation_control.bag import BagError, open_bag

__all__ = ['format_info', 'info']


def _chunk_compressions(reader):
    """Return {compression: chunk count} of the bag's MCAP chunks ('' = none)."""
    found = {}
    for mcap in getattr(reader, '_files', []):
        for block in getattr(mcap, 'blocks', []):
            if block.messages or not block.length:
                continue
            try:
                head = mcap._read_at(block.offset + 9 + 28, 4)
                (size,) = struct.unpack('<I', head)
                name = mcap._read_at(block.offset + 9 + 32, size).decode('utf-8', 'replace')
            except (struct.error, OSError, ValueError):
                name = 'unknown'
            found[name] = found.get(name, 0) + 1
    return found


def info(bag: Union[str, Path]) -> Dict[str, Any]:
    """Return what ``ros2 bag info`` shows about ``bag``, as a dict.

    Keys: path, files [{path, size}], size (bytes), storage, profile, ros_distro,
    start_ns, end_ns, duration_s, messages, compression {chunks: {name: count}, file_format,
    file_mode}, topics [{name, type, count, rate_hz, serialization_format, qos}], metadata
    (True when metadata.yaml was read), problems (what could not be read).

    Args:
        bag: a rosbag2 directory or an .mcap file.

    Raises:
        UsageError: there is no readable bag there.
    """
    try:
        reader = open_bag(bag)
    except BagError as exc:
        raise UsageError(str(exc)) from None
    with reader:
        topics = reader.topics()
        meta = reader.metadata or {}
        files = [{'path': str(p), 'size': p.stat().st_size} for p in reader.files]
        size = sum(f['size'] for f in files)
        meta_path = reader.path / 'metadata.yaml'
        if reader.path.is_dir() and meta_path.is_file():
            size += meta_path.stat().st_size
        start, end = reader.start_time_ns, reader.end_time_ns
        duration = (end - start) / 1e9 if start is not None else 0.0
        entries = []
        for t in sorted(topics, key=lambda t: t.name):
            tm = reader.topic_metadata(t.name)
            entries.append({
                'name': t.name, 'type': t.type, 'count': t.count,
                'rate_hz': (t.count / duration) if duration > 0 else None,
                'serialization_format': tm['serialization_format'],
                'qos': tm['offered_qos_profiles']})
        out = {
            'path': str(reader.path), 'files': files, 'size': size, 'storage': 'mcap',
            'profile': reader.profile, 'ros_distro': meta.get('ros_distro'),
            'start_ns': start, 'end_ns': end, 'duration_s': duration,
            'messages': sum(t.count for t in topics),
            'compression': {'chunks': _chunk_compressions(reader),
                            'file_format': meta.get('compression_format') or '',
                            'file_mode': meta.get('compression_mode') or ''},
            'topics': entries, 'metadata': reader.metadata is not None,
            'problems': bag_problems(reader)}
    return out


def _size_text(size):
    for unit, scale in (('GiB', 1 << 30), ('MiB', 1 << 20), ('KiB', 1 << 10)):
        if size >= scale:
            return f'{size / scale:.1f} {unit}'
    return f'{size} B'


def _time_text(ns):
    if ns is None:
        return '—'
    if ns > 10 ** 17:      # an epoch time stamp (system time), not simulated time
        text = time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(ns // NS_PER_S))
        return f'{text}.{ns % NS_PER_S:09d} ({ns / 1e9:.9f})'
    return f'{ns / 1e9:.9f} s (simulated time)'


def format_info(data: Dict[str, Any]) -> str:
    """Return the info dict as text laid out like ``ros2 bag info``."""
    chunks = data['compression']['chunks']
    comp = ', '.join(f'{name or "none"} ({n} chunk{"s" if n != 1 else ""})'
                     for name, n in sorted(chunks.items())) or 'no chunks'
    lines = [
        f"Files:             {', '.join(Path(f['path']).name for f in data['files'])}",
        f"Bag size:          {_size_text(data['size'])}",
        f"Storage id:        {data['storage']} (profile '{data['profile']}')",
        f"ROS Distro:        {data['ros_distro'] or 'unknown (no metadata.yaml)'}",
        f"Duration:          {data['duration_s']:.9f}s",
        f"Start:             {_time_text(data['start_ns'])}",
        f"End:               {_time_text(data['end_ns'])}",
        f"Messages:          {data['messages']}",
        f"Compression:       chunks: {comp}; rosbag2 file compression: "
        f"{data['compression']['file_format'] or 'none'}",
    ]
    width = max([len(t['name']) for t in data['topics']] + [1])
    type_width = max([len(t['type']) for t in data['topics']] + [1])
    for i, t in enumerate(data['topics']):
        rate = f"{t['rate_hz']:8.2f} Hz" if t['rate_hz'] is not None else '       — Hz'
        head = 'Topic information: ' if i == 0 else ' ' * 19
        lines.append(f"{head}Topic: {t['name']:<{width}} | Type: {t['type']:<{type_width}} | "
                     f"Count: {t['count']:>7} | Rate: {rate} | "
                     f"Serialization Format: {t['serialization_format']}")
    return '\n'.join(lines)
