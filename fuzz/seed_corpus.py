#!/usr/bin/env python3
"""Fills fuzz/corpus/<target>/ with seed inputs (the corpus folders are gitignored).

  python3 fuzz/seed_corpus.py            # from the repository root

* rosbag1_read: the small ROS1 bags of shared/samples/rosbag.js and one lz4 + one bz2 fixture.
* mcap_read:    the small MCAP files of shared/samples (mcap crate, rosbag2 test bags) and one
                fixture (zstd chunks, summary section, ros2msg schemas, cdr messages).
* rosmsg_decode: hand-built inputs in the target's layout: flags byte (bit 0: ROS1 dialect,
                bit 1: prepend a CDR header), u16 LE definition length, definition, payload.

Run with the repository's virtual environment (`.venv/bin/python fuzz/seed_corpus.py`, see
tests/requirements.txt) to also write small generated logs (a few hundred bytes to a few KiB: a
couple of messages per chunk, every compression): they make the fastest seeds, since the copied
samples and fixtures are tens of KiB each and every execution reads the whole input. Without
`mcap`/`rosbags` those are skipped. Files that are missing (no shared/ checkout) are skipped with
a note; re-running overwrites.
"""

import os
import shutil
import struct
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SAMPLES = os.path.join(os.path.dirname(ROOT), "shared", "samples")
if not os.path.isdir(SAMPLES):
    SAMPLES = os.path.join(ROOT, "shared", "samples")
CORPUS = os.path.join(ROOT, "fuzz", "corpus")

COPIES = {
    "rosbag1_read": [
        os.path.join(SAMPLES, "rosbag.js", "example-unsorted-chunks.bag"),
        os.path.join(SAMPLES, "rosbag.js", "no-messages.bag"),
        os.path.join(ROOT, "fixtures", "ros1", "episode_001.bag"),  # bz2 chunks
        os.path.join(ROOT, "fixtures", "ros1", "episode_000.bag"),  # lz4 chunks
    ],
    "mcap_read": [
        os.path.join(SAMPLES, "mcap-crate", "chunk_not_closed.mcap"),
        os.path.join(SAMPLES, "rosbag2", "rosbag2_py", "test", "resources", "mcap", "talker",
                     "talker.mcap"),
        os.path.join(SAMPLES, "rosbag2", "rosbag2_tests", "resources", "mcap", "cdr_test",
                     "cdr_test_0.mcap"),
        os.path.join(ROOT, "fixtures", "mcap", "episode_008.mcap"),
    ],
}

SEP = "=" * 80

TIME2 = "int32 sec\nuint32 nanosec\n"
HEADER2 = "builtin_interfaces/Time stamp\nstring frame_id\n"
HEADER1 = "uint32 seq\ntime stamp\nstring frame_id\n"
JOINT_STATE2 = (
    "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
    f"float64[] effort\n{SEP}\nMSG: std_msgs/Header\n{HEADER2}{SEP}\n"
    f"MSG: builtin_interfaces/Time\n{TIME2}"
)
JOINT_STATE1 = (
    "Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n"
    f"{SEP}\nMSG: std_msgs/Header\n{HEADER1}"
)
BASIC = (
    "bool bool_value\nbyte byte_value\nchar char_value\nfloat32 float32_value\n"
    "float64 float64_value\nint8 int8_value\nuint8 uint8_value\nint16 int16_value\n"
    "uint16 uint16_value\nint32 int32_value\nuint32 uint32_value\nint64 int64_value\n"
    "uint64 uint64_value\n"
)
BOUNDED = (
    "uint8 FLAG=1\nstring<=8 name\nint32[<=4] values\nfloat32[3] fixed\nwstring w\n"
    "string s \"default\"\n"
)


class Cdr:
    """Little-endian CDR body (no 4-byte header), aligned from the body start."""

    def __init__(self):
        self.b = bytearray()

    def align(self, n):
        while len(self.b) % n:
            self.b.append(0)
        return self

    def put(self, fmt, v, size):
        self.align(size)
        self.b += struct.pack("<" + fmt, v)
        return self

    def u32(self, v):
        return self.put("I", v, 4)

    def i32(self, v):
        return self.put("i", v, 4)

    def f64(self, v):
        return self.put("d", v, 8)

    def f32(self, v):
        return self.put("f", v, 4)

    def s(self, text):
        raw = text.encode() + b"\0"
        self.u32(len(raw))
        self.b += raw
        return self


def ros1_str(text):
    raw = text.encode()
    return struct.pack("<I", len(raw)) + raw


def joint_state_cdr():
    w = Cdr().i32(1_700_000_123).u32(456_789_000).s("base_link").u32(2).s("j1").s("j2")
    for k in range(3):
        w.u32(2).f64(k + 0.25).f64(k + 1.5)
    return bytes(w.b)


def joint_state_ros1():
    out = struct.pack("<III", 7, 1_700_000_123, 456_789_000) + ros1_str("base_link")
    out += struct.pack("<I", 2) + ros1_str("j1") + ros1_str("j2")
    for k in range(3):
        out += struct.pack("<Idd", 2, k + 0.25, k + 1.5)
    return out


def basic_cdr():
    return bytes.fromhex(
        "000100000000000000000000000000000000000000000000000000007b000000"
        "0000000000000000000000000000000000000000"
    )


def bounded_cdr():
    w = Cdr().s("abc").u32(2).i32(-1).i32(7).f32(1.0).f32(2.0).f32(3.0)
    w.u32(1).b += b"x\0\0\0"
    w.s("default")
    return bytes(w.b)


def seed(flags, definition, payload):
    text = definition.encode()
    return bytes([flags]) + struct.pack("<H", len(text)) + text + payload


ROSMSG = {
    # flags 2: ROS2 dialect, the target prepends the CDR header for the CDR decode
    "joint_state_ros2": seed(2, JOINT_STATE2, joint_state_cdr()),
    "joint_state_ros1": seed(1, JOINT_STATE1, joint_state_ros1()),
    # the recorded payload carries its own CDR header (flags 0)
    "basic_types_ros2": seed(0, BASIC, basic_cdr()),
    "bounded_ros2": seed(2, BOUNDED, bounded_cdr()),
    "empty_ros1": seed(1, "", b""),
}


def generated(folder_of):
    """Small MCAP files and ROS1 bags written by the mcap and rosbags libraries."""
    try:
        from mcap.writer import CompressionType, Writer as McapWriter
        from rosbags.rosbag1 import Writer as Ros1Writer
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        print("skip generated seeds (no mcap/rosbags; use .venv/bin/python)", file=sys.stderr)
        return
    import tempfile

    string2 = "string data\n"
    for name, compression, chunk_size, chunked in [
        ("gen_zstd.mcap", CompressionType.ZSTD, 64, True),
        ("gen_lz4.mcap", CompressionType.LZ4, 64, True),
        ("gen_none.mcap", CompressionType.NONE, 200, True),
        ("gen_unchunked.mcap", CompressionType.NONE, 64, False),
    ]:
        path = os.path.join(folder_of("mcap_read"), name)
        with open(path, "wb") as f:
            w = McapWriter(f, chunk_size=chunk_size, compression=compression,
                           use_chunking=chunked)
            w.start(profile="ros2", library="quovla fuzz/seed_corpus.py")
            s1 = w.register_schema("std_msgs/msg/String", "ros2msg", string2.encode())
            s2 = w.register_schema("sensor_msgs/msg/JointState", "ros2msg", JOINT_STATE2.encode())
            c1 = w.register_channel("/task", "cdr", s1, {"k": "v"})
            c2 = w.register_channel("/joint_states", "cdr", s2)
            for i in range(4):
                text = Cdr().s(f"msg {i}")
                w.add_message(c1, log_time=1000 + 10 * i, publish_time=1000 + 10 * i,
                              data=b"\0\1\0\0" + bytes(text.b), sequence=i)
                w.add_message(c2, log_time=1005 + 10 * i, publish_time=1005 + 10 * i,
                              data=b"\0\1\0\0" + joint_state_cdr(), sequence=i)
            w.add_metadata("meta", {"a": "b"})
            w.add_attachment(2000, 2000, "att.txt", "text/plain", b"hello")
            w.finish()

    store = get_typestore(Stores.ROS1_NOETIC)
    msg_string = store.types["std_msgs/msg/String"]
    for name, compression in [("gen_none.bag", None),
                              ("gen_lz4.bag", Ros1Writer.CompressionFormat.LZ4),
                              ("gen_bz2.bag", Ros1Writer.CompressionFormat.BZ2)]:
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, name)
            w = Ros1Writer(path)
            if compression is not None:
                w.set_compression(compression)
            w.chunk_threshold = 200
            w.open()
            c1 = w.add_connection("/task", "std_msgs/msg/String", typestore=store, latching=1)
            c2 = w.add_connection("/chatter", "std_msgs/msg/String", typestore=store,
                                  callerid="/talker")
            for i in range(4):
                for conn, t in ((c1, 1000 + 10 * i), (c2, 1005 + 10 * i)):
                    data = store.serialize_ros1(msg_string(data=f"msg {i}"), "std_msgs/msg/String")
                    w.write(conn, t, data)
            w.close()
            shutil.copyfile(path, os.path.join(folder_of("rosbag1_read"), name))


def main():
    for target, files in COPIES.items():
        folder = os.path.join(CORPUS, target)
        os.makedirs(folder, exist_ok=True)
        for path in files:
            if not os.path.isfile(path):
                print(f"skip (missing): {path}", file=sys.stderr)
                continue
            shutil.copyfile(path, os.path.join(folder, os.path.basename(path)))
    folder = os.path.join(CORPUS, "rosmsg_decode")
    os.makedirs(folder, exist_ok=True)
    for name, data in ROSMSG.items():
        with open(os.path.join(folder, name), "wb") as f:
            f.write(data)
    generated(lambda target: os.path.join(CORPUS, target))
    for target in sorted(os.listdir(CORPUS)):
        names = os.listdir(os.path.join(CORPUS, target))
        print(f"{target}: {len(names)} inputs")


if __name__ == "__main__":
    main()
