#!/usr/bin/env python3
"""Write reference decodes of the real sample logs, made by Python `rosbags`, as JSON lines.

Each line: {"log", "type", "dialect", "encoding", "definition", "payload" (hex), "expected"},
where "expected" is the message in quovla's JSON contract (byte arrays as {"base64": ...},
ROS1 time as {"sec", "nsec"}), or {"error": "..."} when rosbags refuses the payload.

    /work/main/.venv/bin/python crates/rosmsg/tools/xcheck.py ../shared/samples /tmp/xcheck.jsonl
    QUOVLA_ROSMSG_XCHECK=/tmp/xcheck.jsonl cargo test -p quovla-rosmsg xcheck -- --ignored

Messages per topic are capped to keep the file small.
"""
import base64
import dataclasses
import json
import sqlite3
import sys
from pathlib import Path

import numpy as np
from rosbags.typesys import Stores, get_typestore, get_types_from_msg
from rosbags.interfaces import Nodetype
from rosbags.rosbag1 import Reader as Ros1Reader

PER_TOPIC = 3


BYTE_TYPES = ("uint8", "byte", "char")


def to_json(obj, store, ros1, desc=None):
    """Convert a rosbags value into the quovla JSON contract, guided by the field type."""
    if isinstance(obj, np.ndarray) or isinstance(obj, (list, tuple)):
        sub = desc[1][0] if desc is not None and desc[0] in (Nodetype.ARRAY, Nodetype.SEQUENCE) else None
        if sub is not None and sub[0] == Nodetype.BASE and sub[1][0] in BYTE_TYPES:
            return {"base64": base64.b64encode(np.asarray(obj, dtype=np.uint8).tobytes()).decode()}
        items = obj.tolist() if isinstance(obj, np.ndarray) else obj
        return [to_json(x, store, ros1, sub) for x in items]
    if isinstance(obj, (bool, int, float, str)) or obj is None:
        return obj
    if isinstance(obj, np.generic):
        return obj.item()
    typ = type(obj).__msgtype__
    if ros1 and typ in ("builtin_interfaces/msg/Time", "builtin_interfaces/msg/Duration"):
        return {"sec": obj.sec, "nsec": obj.nanosec}
    msgdef = store.get_msgdef(typ)
    return {name: to_json(getattr(obj, name), store, ros1, fdesc) for name, fdesc in msgdef.fields
            if name != "structure_needs_at_least_one_member"}


def split_sections(text, root):
    """Split a definition into (name, text) pairs for rosbags' get_types_from_msg."""
    sections = []
    name = root
    cur = []
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.strip() and set(line.strip()) == {"="}:
            sections.append((name, "\n".join(cur)))
            cur = []
            i += 1
            while i < len(lines) and not lines[i].strip().startswith("MSG:"):
                i += 1
            if i < len(lines):
                name = lines[i].strip()[4:].strip()
            i += 1
            continue
        cur.append(line)
        i += 1
    sections.append((name, "\n".join(cur)))
    return sections


def norm(name):
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name


def ros2_store(typename, text):
    store = get_typestore(Stores.EMPTY)
    types = {}
    for name, body in split_sections(text, typename):
        types.update(get_types_from_msg(body, norm(name)))
    store.register(types)
    return store


def sqlite_bags(root):
    for db in sorted(root.rglob("*.db3")):
        con = sqlite3.connect(f"file:{db}?mode=ro&immutable=1", uri=True)
        try:
            defs = {r[0]: (r[1], r[2]) for r in con.execute(
                "select topic_type, encoding, encoded_message_definition from message_definitions")}
        except sqlite3.OperationalError:
            continue
        topics = con.execute("select id, name, type, serialization_format from topics").fetchall()
        for tid, tname, ttype, fmt in topics:
            if ttype not in defs:
                continue
            enc, text = defs[ttype]
            rows = con.execute("select data from messages where topic_id=? order by id limit ?",
                               (tid, PER_TOPIC)).fetchall()
            if not rows:
                continue
            try:
                store = ros2_store(ttype, text)
            except Exception as e:  # noqa: BLE001
                print(f"skip {ttype}: {e}", file=sys.stderr)
                continue
            for (data,) in rows:
                try:
                    msg = store.deserialize_cdr(bytes(data), ttype)
                    expected = to_json(msg, store, False)
                except Exception as e:  # noqa: BLE001
                    expected = {"error": str(e)}
                yield {"log": str(db.relative_to(root)), "type": ttype, "dialect": enc,
                       "encoding": "cdr", "definition": text, "payload": bytes(data).hex(),
                       "expected": expected}


def ros1_bags(root):
    for bag in sorted(root.rglob("*.bag")):
        try:
            reader = Ros1Reader(bag)
            reader.open()
        except Exception as e:  # noqa: BLE001
            print(f"skip {bag}: {e}", file=sys.stderr)
            continue
        store = get_typestore(Stores.EMPTY)
        for conn in reader.connections:
            try:
                store.register(get_types_from_msg_ros1(conn.msgdef.data, conn.msgtype))
            except Exception as e:  # noqa: BLE001
                print(f"types {conn.msgtype}: {e}", file=sys.stderr)
        counts = {}
        for conn, _ts, data in reader.messages():
            if counts.get(conn.topic, 0) >= PER_TOPIC:
                continue
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            try:
                msg = store.deserialize_ros1(data, conn.msgtype)
                expected = to_json(msg, store, True)
            except Exception as e:  # noqa: BLE001
                expected = {"error": str(e)}
            yield {"log": str(bag.relative_to(root)), "type": conn.msgtype, "dialect": "ros1msg",
                   "encoding": "ros1", "definition": conn.msgdef.data, "payload": bytes(data).hex(),
                   "expected": expected}
        reader.close()


def get_types_from_msg_ros1(text, typename):
    types = {}
    for name, body in split_sections(text, typename):
        types.update(get_types_from_msg(body, norm(name)))
    return types


def mcap_logs(root):
    from mcap.reader import make_reader
    for path in sorted(root.rglob("*.mcap")):
        counts = {}
        stores = {}
        try:
            with path.open("rb") as f:
                for schema, channel, message in make_reader(f).iter_messages():
                    if schema is None or counts.get(channel.topic, 0) >= PER_TOPIC:
                        continue
                    counts[channel.topic] = counts.get(channel.topic, 0) + 1
                    text = schema.data.decode()
                    ros1 = schema.encoding == "ros1msg"
                    key = (schema.name, text)
                    try:
                        if key not in stores:
                            store = get_typestore(Stores.EMPTY)
                            store.register(get_types_from_msg_ros1(text, norm(schema.name)))
                            stores[key] = store
                        store = stores[key]
                        typ = norm(schema.name)
                        if ros1:
                            msg = store.deserialize_ros1(message.data, typ)
                        else:
                            msg = store.deserialize_cdr(message.data, typ)
                        expected = to_json(msg, store, ros1)
                    except Exception as e:  # noqa: BLE001
                        expected = {"error": str(e)}
                    yield {"log": str(path.relative_to(root)), "type": schema.name,
                           "dialect": schema.encoding, "encoding": channel.message_encoding,
                           "definition": text, "payload": bytes(message.data).hex(),
                           "expected": expected}
        except Exception as e:  # noqa: BLE001
            print(f"stop {path}: {e}", file=sys.stderr)


def main():
    root = Path(sys.argv[1])
    out = Path(sys.argv[2])
    n = 0
    with out.open("w") as f:
        for rec in list(sqlite_bags(root)) + list(ros1_bags(root)) + list(mcap_logs(root)):
            f.write(json.dumps(rec) + "\n")
            n += 1
    print(f"wrote {n} records to {out}")


if __name__ == "__main__":
    main()
