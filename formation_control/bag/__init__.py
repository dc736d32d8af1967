"""Bags: rosbag2-compatible MCAP bags written and read without a ROS context.

A bag is a rosbag2 directory, as ``ros2 bag record -s mcap`` (Jazzy) writes it::

    <bag>/metadata.yaml        rosbag2 metadata, version 9      (metadata)
    <bag>/<bag>_0.mcap         MCAP, profile ``ros2``           (writer, reader, mcap_format)

Modules: ``mcap_format`` (opcodes, record layouts), ``definitions`` (message definitions, type
hashes), ``qos`` (offered QoS profiles), ``metadata`` (metadata.yaml), ``writer``
(BagWriter), ``mcap_reader`` (one MCAP file, truncation-tolerant), ``reader`` (BagReader,
open_bag), ``messages`` (message classes, deserialize), ``cdr`` (CDR encoding of the few types
the offline tools write), ``errors`` (BagError, BagWriteError). The names below are the public API.
"""

from formation_control.bag.definitions import (
    message_definition, share_directory, type_description_hash)
from formation_control.bag.errors import BagError, BagWriteError
from formation_control.bag.messages import deserialize, get_message_class
from formation_control.bag.qos import (
    INFINITE_DURATION_NS, parse_qos_profiles, qos_profile, qos_profiles_yaml)
from formation_control.bag.reader import BagMessage, BagReader, open_bag, TopicInfo
from formation_control.bag.writer import BagWriter, COMPRESSIONS, DEFAULT_CHUNK_SIZE

__all__ = [
    'BagError', 'BagMessage', 'BagReader', 'BagWriteError', 'BagWriter', 'COMPRESSIONS',
    'DEFAULT_CHUNK_SIZE',
    'INFINITE_DURATION_NS', 'TopicInfo', 'deserialize', 'get_message_class',
    'message_definition', 'open_bag', 'parse_qos_profiles', 'qos_profile', 'qos_profiles_yaml',
    'share_directory', 'type_description_hash',
]
