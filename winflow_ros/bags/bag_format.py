"""The rosbag2 files as this package writes and repairs them: metadata.yaml, and the MCAP records that end
a file between two flushes. Shared by the crash-safe writer (bag_writer) and the repair (bag_repair).
"""
from __future__ import annotations

import struct
from dataclasses import dataclass, field
from io import StringIO
from pathlib import Path

from rosbags.interfaces import Qos
from rosbags.rosbag2.metadata import dump_qos_v9
from rosbags.typesys import Stores, get_typestore
from ruamel.yaml import YAML

from winflow_common.atomic_file import atomic_write_bytes

BAG_VERSION = 9  # rosbag2 metadata version written by ROS 2 Jazzy
METADATA = "metadata.yaml"
MCAP_MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_DATA_END = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x0F
# What ends the data section of an MCAP file between two flushes: a data end record, then a footer
# that points to no summary (readers then scan the data section), 50 bytes in all.
MCAP_TAIL = (bytes([OP_DATA_END]) + struct.pack("<QI", 4, 0)
             + bytes([OP_FOOTER]) + struct.pack("<QQQI", 20, 0, 0, 0) + MCAP_MAGIC)
FOOTER_SIZE = 37  # op, length, summary start, summary offset start, crc, magic
STORAGE_SUFFIXES = {".mcap": "mcap", ".db3": "sqlite3"}


@dataclass
class TopicCount:
    """One topic of a bag and the messages it has (a metadata.yaml topics_with_message_count entry)."""

    name: str
    msgtype: str
    serialization_format: str = "cdr"
    offered_qos_profiles: list[Qos] = field(default_factory=list)
    type_description_hash: str = ""
    message_count: int = 0


def metadata_text(storage_id: str, file_name: str, topics: list[TopicCount], start_ns: int | None,
                  end_ns: int | None) -> str:
    """metadata.yaml of a one-file bag, as rosbags' writer (and rosbag2 Jazzy) writes it."""
    count = sum(t.message_count for t in topics)
    start = start_ns if count and start_ns is not None else 0
    duration = max(0, (end_ns or 0) - start) if count else 0
    information = {
        "version": BAG_VERSION,
        "storage_identifier": storage_id,
        "relative_file_paths": [file_name],
        "duration": {"nanoseconds": duration},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": count,
        "topics_with_message_count": [
            {"topic_metadata": {"name": t.name, "type": t.msgtype, "serialization_format": t.serialization_format,
                                "offered_qos_profiles": dump_qos_v9(t.offered_qos_profiles),
                                "type_description_hash": t.type_description_hash},
             "message_count": t.message_count}
            for t in topics],
        "compression_format": "",
        "compression_mode": "",
        "files": [{"path": file_name, "starting_time": {"nanoseconds_since_epoch": start},
                   "duration": {"nanoseconds": duration}, "message_count": count}],
        "custom_data": None,
        "ros_distro": "rosbags",
    }
    yaml = YAML(typ="safe")
    yaml.default_flow_style = False
    stream = StringIO()
    yaml.dump({"rosbag2_bagfile_information": information}, stream)
    return stream.getvalue()


def write_metadata(bag: Path, storage_id: str, file_name: str, topics: list[TopicCount], start_ns: int | None,
                   end_ns: int | None) -> None:
    """Replace bag/metadata.yaml atomically: a kill leaves the old one or the new one, never half of one."""
    atomic_write_bytes(bag / METADATA, metadata_text(storage_id, file_name, topics, start_ns, end_ns).encode())


def type_hash(msgtype: str) -> str:
    """RIHS01 hash of a type the Jazzy typestore knows ('' for others): rosbag2 metadata lists it."""
    store = get_typestore(Stores.ROS2_JAZZY)
    return store.hash_rihs01(msgtype) if msgtype in store.fielddefs else ""
