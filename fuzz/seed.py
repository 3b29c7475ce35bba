#!/usr/bin/env python3
"""Seeds the fuzz corpora from the fixture recordings and the repository's own files.

Usage: seed.py SHARED REPO CORPUS_DIR

SHARED is the shared fixture folder (with fixtures/ and fixtures/formats/), REPO the repository
root (examples/recordings/, weights/), CORPUS_DIR the folder that gets one sub-folder per fuzz
target. Only the standard library is needed; the `zstd` and `lz4` command-line tools, where
installed, decompress the fixtures' compressed MCAP chunks and AEDAT4 packets and compress the
small recordings written here (without them those seeds are left out).

The fixtures are real recordings of 0.1-4 MB; fuzzing wants inputs of a few KiB. So the seeds
are small recordings written here in each format from the fixtures' own schemas, connections,
headers and first messages, with the event payloads cut short (a message keeps its first events
and its length fields say so), plus the fixtures' first bytes and whole small fixtures.
"""

import bz2
import json
import os
import shutil
import sqlite3
import struct
import subprocess
import sys
import zlib
from pathlib import Path

# What the targets expect in front of the data (see fuzz_targets/*.rs).
CTRL_SEEDS = [
    bytes([0x07, 0, 0, 0, 0, 0, 0, 0]),  # 64 KiB reads
    bytes([0x00, 1, 2, 3, 4, 5, 6, 7]),  # byte by byte
    bytes([0x1A, 9, 8, 7, 6, 5, 4, 3]),  # up to 16 bytes, probed end / lenient
    bytes([0x0D, 0x55, 0xAA, 0x11, 0x22, 0x33, 0x44, 0x99]),  # up to 4099 bytes, probed end
]
FOLDER_SEP = b"\n--ereformer-fuzz-file--\n"
# Payload bytes kept per message.
PAYLOAD_KEEP = 600
# Messages kept per recording.
MESSAGES_KEEP = 3


def tool(name):
    return shutil.which(name)


def run_tool(args, data):
    try:
        return subprocess.run(args, input=data, capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None


def zstd_d(data):
    return run_tool(["zstd", "-d", "-q", "-c"], data) if tool("zstd") else None


def zstd_c(data):
    return run_tool(["zstd", "-q", "-c", "-3"], data) if tool("zstd") else None


def lz4_d(data):
    return run_tool(["lz4", "-d", "-q", "-c"], data) if tool("lz4") else None


def lz4_c(data):
    # Content size in the frame header, as the MCAP and AEDAT writers' liblz4 leaves it out or
    # in: both are valid frames.
    return run_tool(["lz4", "-q", "-c", "-1"], data) if tool("lz4") else None


class Out:
    """Writes seeds, one folder per target, keeping each under the target's max_len."""

    def __init__(self, root, max_len):
        self.root = Path(root)
        self.max_len = max_len
        self.counts = {}

    def put(self, target, name, data):
        limit = self.max_len[target]
        data = data[:limit]
        d = self.root / target
        d.mkdir(parents=True, exist_ok=True)
        (d / name).write_bytes(data)
        self.counts[target] = self.counts.get(target, 0) + 1

    def put_ctrl(self, target, name, data, variants=2):
        for i, ctrl in enumerate(CTRL_SEEDS[:variants]):
            self.put(target, f"{name}.c{i}", ctrl + data)


# ---- CDR and ROS 1 fields ----


class Cdr:
    """A CDR reader with the alignment rules of docs/formats.md §7.2 (origin after the 4-byte
    header)."""

    def __init__(self, data):
        self.d = data
        self.p = 4

    def align(self, n):
        rel = self.p - 4
        self.p += (-rel) % n

    def u8(self):
        v = self.d[self.p]
        self.p += 1
        return v

    def u16(self):
        self.align(2)
        v = struct.unpack_from("<H", self.d, self.p)[0]
        self.p += 2
        return v

    def u32(self):
        self.align(4)
        v = struct.unpack_from("<I", self.d, self.p)[0]
        self.p += 4
        return v

    def u64(self):
        self.align(8)
        v = struct.unpack_from("<Q", self.d, self.p)[0]
        self.p += 8
        return v

    def string(self):
        n = self.u32()
        s = self.d[self.p : self.p + n]
        self.p += n
        return s

    def seq(self):
        n = self.u32()
        s = self.d[self.p : self.p + n]
        self.p += n
        return s


class CdrW:
    def __init__(self):
        self.o = bytearray(b"\x00\x01\x00\x00")

    def align(self, n):
        while (len(self.o) - 4) % n:
            self.o.append(0)

    def u8(self, v):
        self.o.append(v)

    def u16(self, v):
        self.align(2)
        self.o += struct.pack("<H", v)

    def u32(self, v):
        self.align(4)
        self.o += struct.pack("<I", v)

    def u64(self, v):
        self.align(8)
        self.o += struct.pack("<Q", v)

    def raw_string(self, s):
        self.u32(len(s))
        self.o += s

    def seq(self, b):
        self.u32(len(b))
        self.o += b


class Ros1:
    def __init__(self, data):
        self.d = data
        self.p = 0

    def u8(self):
        v = self.d[self.p]
        self.p += 1
        return v

    def u32(self):
        v = struct.unpack_from("<I", self.d, self.p)[0]
        self.p += 4
        return v

    def u64(self):
        v = struct.unpack_from("<Q", self.d, self.p)[0]
        self.p += 8
        return v

    def string(self):
        n = self.u32()
        s = self.d[self.p : self.p + n]
        self.p += n
        return s


def kind_of(schema):
    parts = schema.strip().split("/")
    pkg, ty = (parts[0], parts[-1]) if len(parts) in (2, 3) else ("", "")
    if (pkg, ty) in (("event_camera_msgs", "EventPacket"), ("event_array_msgs", "EventArray")):
        return "packet"
    if (pkg, ty) in (("dvs_msgs", "EventArray"), ("prophesee_event_msgs", "EventArray")):
        return "array"
    return None


def trim_message(kind, ser, data, keep=PAYLOAD_KEEP):
    """The same message with its events cut to about `keep` bytes; None if it does not parse.

    Returns (message bytes, payload encoding or None, payload bytes or None, ctx) where ctx is
    (time_base, width, height) for EventPackets."""
    try:
        if ser == "cdr":
            r = Cdr(data)
            sec, nsec = r.u32(), r.u32()
            frame = r.string()
            h, w = r.u32(), r.u32()
            if kind == "packet":
                seq, tb = r.u64(), r.u64()
                enc = r.string()
                be = r.u8()
                ev = r.seq()
                ev = ev[: keep - keep % 8]
                o = CdrW()
                o.u32(sec), o.u32(nsec), o.raw_string(frame), o.u32(h), o.u32(w)
                o.u64(seq), o.u64(tb), o.raw_string(enc), o.u8(be), o.seq(ev)
                return bytes(o.o), enc.rstrip(b"\0").decode(), ev, (tb, w, h)
            n = r.u32()
            start = r.p
            k = min(n, keep // 14)
            for _ in range(k):
                r.u16(), r.u16(), r.u32(), r.u32(), r.u8()
            body = data[start : r.p]
            o = CdrW()
            o.u32(sec), o.u32(nsec), o.raw_string(frame), o.u32(h), o.u32(w), o.u32(k)
            # The elements keep their alignment: the origin-relative offset of the count's end
            # is the same in both messages.
            assert len(o.o) == start
            return bytes(o.o) + body, None, None, None
        r = Ros1(data)
        hseq, sec, nsec = r.u32(), r.u32(), r.u32()
        frame = r.string()
        h, w = r.u32(), r.u32()
        head = data[: r.p]
        if kind == "packet":
            seq, tb = r.u64(), r.u64()
            enc = r.string()
            be = r.u8()
            n = r.u32()
            ev = data[r.p : r.p + n][: keep - keep % 8]
            o = bytearray(head)
            o += struct.pack("<QQI", seq, tb, len(enc)) + enc + bytes([be])
            o += struct.pack("<I", len(ev)) + ev
            return bytes(o), enc.decode(), ev, (tb, w, h)
        n = r.u32()
        k = min(n, keep // 13)
        return head + struct.pack("<I", k) + data[r.p : r.p + 13 * k], None, None, None
    except (IndexError, struct.error, AssertionError, UnicodeDecodeError):
        return None


# ---- MCAP ----

MCAP_MAGIC = b"\x89MCAP0\r\n"


def mcap_str(b, p):
    n = struct.unpack_from("<I", b, p)[0]
    return b[p + 4 : p + 4 + n].decode("utf-8", "replace"), p + 4 + n


def read_mcap(path):
    """(schemas {id: (name, encoding, data)}, channels {id: (schema, topic, enc, meta)},
    messages [(channel, seq, log, pub, data)]) of the data section; compressed chunks that
    cannot be decompressed here are skipped."""
    b = Path(path).read_bytes()
    schemas, channels, messages = {}, {}, []

    def walk(buf, pos, end, top):
        while pos + 9 <= end:
            op = buf[pos]
            ln = struct.unpack_from("<Q", buf, pos + 1)[0]
            body = buf[pos + 9 : pos + 9 + ln]
            if len(body) < ln:
                return
            if op == 0x03:
                sid = struct.unpack_from("<H", body, 0)[0]
                name, p = mcap_str(body, 2)
                enc, p = mcap_str(body, p)
                n = struct.unpack_from("<I", body, p)[0]
                schemas[sid] = (name, enc, body[p + 4 : p + 4 + n])
            elif op == 0x04:
                cid, sid = struct.unpack_from("<HH", body, 0)
                topic, p = mcap_str(body, 4)
                enc, p = mcap_str(body, p)
                n = struct.unpack_from("<I", body, p)[0]
                channels[cid] = (sid, topic, enc, body[p + 4 : p + 4 + n])
            elif op == 0x05:
                cid, seq, log, pub = struct.unpack_from("<HIQQ", body, 0)
                messages.append((cid, seq, log, pub, body[22:]))
            elif op == 0x06 and top:
                comp, p = mcap_str(body, 28)
                n = struct.unpack_from("<Q", body, p)[0]
                data = body[p + 8 : p + 8 + n]
                if comp == "zstd":
                    data = zstd_d(data)
                elif comp == "lz4":
                    data = lz4_d(data)
                if data is not None:
                    walk(data, 0, len(data), False)
            elif op in (0x0F, 0x02) and top:
                return
            pos += 9 + ln

    if b.startswith(MCAP_MAGIC):
        walk(b, 8, len(b), True)
    return schemas, channels, messages


def rec(op, body):
    return bytes([op]) + struct.pack("<Q", len(body)) + body


def s_(s):
    s = s.encode() if isinstance(s, str) else s
    return struct.pack("<I", len(s)) + s


def write_mcap(schemas, channels, messages, chunk=None, summary=True):
    """A complete MCAP file: header, schemas, channels, messages (in one chunk compressed with
    `chunk`: '', 'zstd', 'lz4'; or unchunked when None), data end, summary, footer."""
    out = bytearray(MCAP_MAGIC)
    out += rec(0x01, s_("ros2") + s_("ereformer-fuzz-seed"))
    records = bytearray()
    for sid, (name, enc, data) in schemas.items():
        records += rec(0x03, struct.pack("<H", sid) + s_(name) + s_(enc) + s_(data))
    for cid, (sid, topic, enc, meta) in channels.items():
        records += rec(0x04, struct.pack("<HH", cid, sid) + s_(topic) + s_(enc) + s_(meta))
    msg_offsets = []
    for cid, seq, log, pub, data in messages:
        msg_offsets.append((cid, log, len(records)))
        records += rec(0x05, struct.pack("<HIQQ", cid, seq, log, pub) + data)
    times = [m[2] for m in messages] or [0]
    chunk_index = None
    if chunk is None:
        out += records
    else:
        body = bytes(records)
        if chunk == "zstd":
            comp = zstd_c(body)
        elif chunk == "lz4":
            comp = lz4_c(body)
        else:
            comp = body
        if comp is None:
            return None
        start = len(out)
        out += rec(
            0x06,
            struct.pack("<QQQI", min(times), max(times), len(body), zlib.crc32(body))
            + s_(chunk)
            + struct.pack("<Q", len(comp))
            + comp,
        )
        chunk_len = len(out) - start
        # Message indexes, one per channel.
        mi_start = len(out)
        for cid in channels:
            entries = b"".join(
                struct.pack("<QQ", log, off) for c, log, off in msg_offsets if c == cid
            )
            out += rec(0x07, struct.pack("<H", cid) + struct.pack("<I", len(entries)) + entries)
        mi_len = len(out) - mi_start
        chunk_index = (min(times), max(times), start, chunk_len, mi_start, mi_len, chunk, len(comp), len(body))
    out += rec(0x0F, struct.pack("<I", 0))
    summary_start = 0
    if summary:
        summary_start = len(out)
        groups = []
        g = len(out)
        for sid, (name, enc, data) in schemas.items():
            out += rec(0x03, struct.pack("<H", sid) + s_(name) + s_(enc) + s_(data))
        if schemas:
            groups.append((0x03, g, len(out) - g))
        g = len(out)
        for cid, (sid, topic, enc, meta) in channels.items():
            out += rec(0x04, struct.pack("<HH", cid, sid) + s_(topic) + s_(enc) + s_(meta))
        if channels:
            groups.append((0x04, g, len(out) - g))
        g = len(out)
        counts = {}
        for m in messages:
            counts[m[0]] = counts.get(m[0], 0) + 1
        cmap = b"".join(struct.pack("<HQ", c, n) for c, n in counts.items())
        out += rec(
            0x0B,
            struct.pack(
                "<QHIIIIQQ",
                len(messages),
                len(schemas),
                len(channels),
                0,
                0,
                1 if chunk_index else 0,
                min(times),
                max(times),
            )
            + struct.pack("<I", len(cmap))
            + cmap,
        )
        groups.append((0x0B, g, len(out) - g))
        if chunk_index:
            g = len(out)
            t0, t1, start, clen, mis, mil, comp, csize, usize = chunk_index
            mio = b""
            off = mis
            for cid in channels:
                mio += struct.pack("<HQ", cid, off)
                n = sum(1 for c, _, _ in msg_offsets if c == cid)
                off += 9 + 2 + 4 + 16 * n
            out += rec(
                0x08,
                struct.pack("<QQQQ", t0, t1, start, clen)
                + struct.pack("<I", len(mio))
                + mio
                + struct.pack("<Q", mil)
                + s_(comp)
                + struct.pack("<QQ", csize, usize),
            )
            groups.append((0x08, g, len(out) - g))
        offsets_start = len(out)
        for op, start, length in groups:
            out += rec(0x0E, struct.pack("<BQQ", op, start, length))
        footer = struct.pack("<QQI", summary_start, offsets_start, 0)
    else:
        footer = struct.pack("<QQI", 0, 0, 0)
    out += rec(0x02, footer)
    out += MCAP_MAGIC
    return bytes(out)


def small_messages(schemas, channels, messages, keep=MESSAGES_KEEP):
    """The first `keep` messages of each event channel with trimmed payloads, and the first
    message of every other channel."""
    out, taken = [], {}
    for cid, seq, log, pub, data in messages:
        ch = channels.get(cid)
        if ch is None:
            continue
        schema = schemas.get(ch[0], ("", "", b""))[0]
        kind = kind_of(schema)
        n = taken.get(cid, 0)
        if kind is None:
            if n == 0 and len(data) <= 4096:
                out.append((cid, seq, log, pub, data))
                taken[cid] = 1
            continue
        if n >= keep:
            continue
        t = trim_message(kind, ch[2], data)
        if t is None:
            continue
        out.append((cid, seq, log, pub, t[0]))
        taken[cid] = n + 1
    return out


# ---- ROS 1 bag ----

BAG_MAGIC = b"#ROSBAG V2.0\n"


def bag_fields(h):
    d, i = {}, 0
    while i + 4 <= len(h):
        n = struct.unpack_from("<I", h, i)[0]
        f = h[i + 4 : i + 4 + n]
        k, _, v = f.partition(b"=")
        d[k] = v
        i += 4 + n
    return d


def bag_header(fields):
    out = b""
    for k, v in fields:
        f = k + b"=" + v
        out += struct.pack("<I", len(f)) + f
    return out


def bag_record(fields, data):
    h = bag_header(fields)
    return struct.pack("<I", len(h)) + h + struct.pack("<I", len(data)) + data


def read_bag(path):
    """(connections {id: (topic, conn data)}, messages [(conn, time bytes, data)])."""
    b = Path(path).read_bytes()
    conns, msgs = {}, []

    def walk(buf, pos):
        while pos + 4 <= len(buf):
            hl = struct.unpack_from("<I", buf, pos)[0]
            h = bag_fields(buf[pos + 4 : pos + 4 + hl])
            dl = struct.unpack_from("<I", buf, pos + 4 + hl)[0]
            data = buf[pos + 8 + hl : pos + 8 + hl + dl]
            op = h.get(b"op", b"\0")[0]
            if op == 0x05:
                comp = h.get(b"compression", b"none")
                if comp == b"none":
                    walk(data, 0)
                elif comp == b"bz2":
                    walk(bz2.decompress(data), 0)
            elif op == 0x07:
                cid = struct.unpack("<I", h[b"conn"])[0]
                conns[cid] = (h[b"topic"], data)
            elif op == 0x02:
                cid = struct.unpack("<I", h[b"conn"])[0]
                msgs.append((cid, h[b"time"], data))
            pos += 8 + hl + dl

    if b.startswith(BAG_MAGIC):
        walk(b, len(BAG_MAGIC))
    return conns, msgs


def write_bag(conns, msgs, compression=b"none", index=True):
    """A bag with one chunk holding the connections and messages, its index records, and
    (with `index`) the index section: connections and chunk info."""
    inner = bytearray()
    offsets = []
    for cid, (topic, data) in conns.items():
        inner += bag_record([(b"op", b"\x07"), (b"conn", struct.pack("<I", cid)), (b"topic", topic)], data)
    for cid, time, data in msgs:
        offsets.append((cid, time, len(inner)))
        inner += bag_record([(b"op", b"\x02"), (b"conn", struct.pack("<I", cid)), (b"time", time)], data)
    inner = bytes(inner)
    if compression == b"bz2":
        body = bz2.compress(inner)
    elif compression == b"lz4":
        body = lz4_c(inner)
        if body is None:
            return None
    else:
        body = inner
    chunk = bag_record(
        [(b"op", b"\x05"), (b"compression", compression), (b"size", struct.pack("<I", len(inner)))],
        body,
    )
    out = bytearray(BAG_MAGIC)
    header_at = len(out)
    out += b"\0" * 4096  # the bag header record, written once the index position is known
    chunk_pos = len(out)
    out += chunk
    for cid in conns:
        entries = b"".join(t + struct.pack("<I", off) for c, t, off in offsets if c == cid)
        n = len(entries) // 12
        out += bag_record(
            [(b"op", b"\x04"), (b"ver", struct.pack("<I", 1)), (b"conn", struct.pack("<I", cid)), (b"count", struct.pack("<I", n))],
            entries,
        )
    index_pos = len(out) if index else 0
    if index:
        for cid, (topic, data) in conns.items():
            out += bag_record([(b"op", b"\x07"), (b"conn", struct.pack("<I", cid)), (b"topic", topic)], data)
        times = [t for _, t, _ in msgs] or [b"\0" * 8]
        counts = b"".join(
            struct.pack("<II", cid, sum(1 for c, _, _ in msgs if c == cid)) for cid in conns
        )
        out += bag_record(
            [
                (b"op", b"\x06"),
                (b"ver", struct.pack("<I", 1)),
                (b"chunk_pos", struct.pack("<Q", chunk_pos)),
                (b"start_time", min(times)),
                (b"end_time", max(times)),
                (b"count", struct.pack("<I", len(conns))),
            ],
            counts,
        )
    fields = [
        (b"op", b"\x03"),
        (b"index_pos", struct.pack("<Q", index_pos)),
        (b"conn_count", struct.pack("<I", len(conns) if index else 0)),
        (b"chunk_count", struct.pack("<I", 1 if index else 0)),
    ]
    h = bag_header(fields)
    pad = 4096 - 8 - len(h)
    out[header_at : header_at + 4096] = struct.pack("<I", len(h)) + h + struct.pack("<I", pad) + b" " * pad
    return bytes(out)


def conn_type(conn_data):
    return bag_fields(conn_data).get(b"type", b"").decode("utf-8", "replace")


# ---- rosbag2 sqlite ----


def read_db3(path):
    db = sqlite3.connect(f"file:{path}?mode=ro&immutable=1", uri=True)
    schema = [r[0] for r in db.execute("SELECT sql FROM sqlite_master WHERE sql IS NOT NULL")]
    topics = db.execute("SELECT * FROM topics").fetchall()
    topic_cols = [d[0] for d in db.execute("SELECT * FROM topics").description]
    msgs = db.execute("SELECT id, topic_id, timestamp, data FROM messages ORDER BY id LIMIT 50").fetchall()
    extra = {}
    for t in ("schema", "metadata", "message_definitions"):
        try:
            extra[t] = db.execute(f"SELECT * FROM {t}").fetchall()
        except sqlite3.Error:
            pass
    db.close()
    return schema, topic_cols, topics, msgs, extra


def write_db3(path, schema, topic_cols, topics, msgs, extra, order="asc", index=True):
    if os.path.exists(path):
        os.remove(path)
    db = sqlite3.connect(path)
    db.execute("PRAGMA page_size = 512")
    db.execute("PRAGMA journal_mode = DELETE")
    for sql in schema:
        if not index and sql.upper().startswith("CREATE INDEX"):
            continue
        db.execute(sql)
    q = ",".join("?" * len(topic_cols))
    db.executemany(f"INSERT INTO topics ({','.join(topic_cols)}) VALUES ({q})", topics)
    if order == "desc":
        # Rows in an id order that disagrees with their timestamps.
        n = len(msgs)
        msgs = [(i + 1, t, ts, d) for i, (_, t, ts, d) in enumerate(msgs)]
        msgs = [(mid, t, msgs[n - 1 - k][2], d) for k, (mid, t, ts, d) in enumerate(msgs)]
    db.executemany("INSERT INTO messages (id, topic_id, timestamp, data) VALUES (?,?,?,?)", msgs)
    for t, rows in extra.items():
        if rows:
            q = ",".join("?" * len(rows[0]))
            db.executemany(f"INSERT INTO {t} VALUES ({q})", rows)
    db.commit()
    db.execute("VACUUM")
    db.close()
    return Path(path).read_bytes()


# ---- AEDAT4 ----


def fb_field(buf, table, field):
    """Offset in `buf` of a FlatBuffers table field, or None."""
    vt = table - struct.unpack_from("<i", buf, table)[0]
    vt_len = struct.unpack_from("<H", buf, vt)[0]
    if 4 + 2 * field >= vt_len:
        return None
    off = struct.unpack_from("<H", buf, vt + 4 + 2 * field)[0]
    return table + off if off else None


def small_aedat4(path, keep_events=40, keep_packets=2):
    """Header and the first packets with their event vectors cut short, no data table; with
    the packets as stored (LZ4) and uncompressed. None without the lz4 tool."""
    b = Path(path).read_bytes()
    if not b.startswith(b"#!AER-DAT4.0\r\n") or not tool("lz4"):
        return []
    hsize = struct.unpack_from("<i", b, 14)[0]
    header = bytearray(b[18 : 18 + hsize])
    root = struct.unpack_from("<I", header, 0)[0]
    comp_at = fb_field(header, root, 0)
    table_at = fb_field(header, root, 1)
    pos = 18 + hsize
    packets = []
    while pos + 8 <= len(b) and len(packets) < keep_packets:
        sid, size = struct.unpack_from("<ii", b, pos)
        body = b[pos + 8 : pos + 8 + size]
        raw = lz4_d(body)
        if raw is None:
            break
        raw = bytearray(raw)
        # Size-prefixed: u32 size, u32 root offset, identifier.
        r = 4 + struct.unpack_from("<I", raw, 4)[0]
        el = fb_field(raw, r, 0)
        if el is not None:
            vec = el + struct.unpack_from("<I", raw, el)[0]
            n = struct.unpack_from("<I", raw, vec)[0]
            ident = bytes(raw[8:12])
            if ident == b"EVTS" and n > keep_events and vec + 4 + 16 * n == len(raw):
                struct.pack_into("<I", raw, vec, keep_events)
                raw = raw[: vec + 4 + 16 * keep_events]
                struct.pack_into("<I", raw, 0, len(raw) - 4)
        packets.append((sid, bytes(raw)))
        pos += 8 + size
    seeds = []
    for compression in (1, 0):
        h = bytearray(header)
        if table_at is not None:
            struct.pack_into("<q", h, table_at, -1)
        if comp_at is not None:
            struct.pack_into("<i", h, comp_at, compression)
        elif compression == 0:
            continue
        out = bytearray(b[:14]) + struct.pack("<i", len(h)) + h
        for sid, raw in packets:
            body = lz4_c(raw) if compression == 1 else raw
            if body is None:
                return seeds
            out += struct.pack("<ii", sid, len(body)) + body
        seeds.append(bytes(out))
    return seeds


# ---- HDF5 ----


def shrink_contiguous_hdf5(b, n, row_bytes, keep):
    """An HDF5 file (superblock 0) whose last object is a contiguous dataset of `n` rows of
    `row_bytes`, cut to its first `keep` rows: the dataspace dimensions, the layout's size and
    the superblock's end-of-file address patched in place. None if the file is not like that."""
    if b[:8] != b"\x89HDF\r\n\x1a\n" or b[8] != 0:
        return None
    dims = struct.pack("<Q", n)
    size = struct.pack("<Q", n * row_bytes)
    at = b.find(size)
    if at < 8:
        return None
    addr = struct.unpack_from("<Q", b, at - 8)[0]
    if addr + n * row_bytes != len(b):
        return None
    out = bytearray(b[: addr + keep * row_bytes])
    i = out.find(dims)
    while 0 <= i < addr:
        struct.pack_into("<Q", out, i, keep)
        i = out.find(dims, i + 8)
    struct.pack_into("<Q", out, at, keep * row_bytes)
    struct.pack_into("<Q", out, 40, len(out))
    return bytes(out)


# ---- depth images, checkpoints, configs ----


def image_cdr(h, w, enc, data, be=0, step=None):
    o = CdrW()
    o.u32(1_700_000_000), o.u32(5), o.raw_string(b"cam\0"), o.u32(h), o.u32(w)
    o.raw_string(enc + b"\0"), o.u8(be), o.u32(step if step is not None else len(data) // max(h, 1)), o.seq(data)
    return bytes(o.o)


def image_ros1(h, w, enc, data, be=0, step=None):
    out = struct.pack("<III", 3, 1_700_000_000, 5) + s_(b"cam")
    out += struct.pack("<II", h, w) + s_(enc) + bytes([be])
    out += struct.pack("<I", step if step is not None else len(data) // max(h, 1)) + s_(data)
    return out


def safetensors(tensors, metadata=None):
    header, data = {}, bytearray()
    for name, (dtype, shape, raw) in tensors.items():
        header[name] = {"dtype": dtype, "shape": shape, "data_offsets": [len(data), len(data) + len(raw)]}
        data += raw
    if metadata is not None:
        header["__metadata__"] = metadata
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * (-len(h) % 8)
    return struct.pack("<Q", len(h)) + h + bytes(data)


def tiny_ereformer_tensors(embed=6, depths=(1, 1, 1, 1), heads=(2, 3, 4, 6), ws=2, in_chans=3, dtype="F32"):
    """The tensors `EreformerConfig::from_weights` reads, with their real shapes."""
    size = {"F32": 4, "F16": 2, "BF16": 2, "F64": 8, "I64": 8}[dtype]

    def t(shape):
        n = 1
        for d in shape:
            n *= d
        return (dtype, list(shape), b"\0" * (n * size))

    out = {"SwinTransformer.patch_embed.projection.weight": t([embed, in_chans, 4, 4])}
    side = 2 * ws - 1
    for i in range(4):
        for b in range(depths[i]):
            out[f"SwinTransformer.stages.{i}.blocks.{b}.norm1.weight"] = t([embed << i])
        out[f"SwinTransformer.stages.{i}.blocks.0.attn.w_msa.relative_position_bias_table"] = t([side * side, heads[i]])
    return out


def torch_zip(tensors, config):
    """A `torch.save` zip pickle (`archive/data.pkl` + `archive/data/N`) of
    {"state_dict": OrderedDict(name -> tensor), "config": config}, written with the standard
    pickle module by naming the torch callables the reader resolves."""
    import io
    import pickle
    import types
    import zipfile

    torch = types.ModuleType("torch")
    utils = types.ModuleType("torch._utils")
    sys.modules.setdefault("torch", torch)
    sys.modules.setdefault("torch._utils", utils)
    torch = sys.modules["torch"]
    utils = sys.modules["torch._utils"]

    def _rebuild_tensor_v2(*a):
        raise RuntimeError

    _rebuild_tensor_v2.__module__ = "torch._utils"
    _rebuild_tensor_v2.__qualname__ = "_rebuild_tensor_v2"
    utils._rebuild_tensor_v2 = _rebuild_tensor_v2

    class FloatStorage:
        pass

    FloatStorage.__module__ = "torch"
    FloatStorage.__qualname__ = "FloatStorage"
    torch.FloatStorage = FloatStorage

    class Storage:
        def __init__(self, key, numel):
            self.key, self.numel = key, numel

    class Tensor:
        def __init__(self, key, shape):
            self.storage = Storage(key, _numel(shape))
            self.shape = shape

        def __reduce__(self):
            stride, acc = [], 1
            for d in reversed(self.shape):
                stride.insert(0, acc)
                acc *= d
            import collections

            return (_rebuild_tensor_v2, (self.storage, 0, tuple(self.shape), tuple(stride), False, collections.OrderedDict()))

    def _numel(shape):
        n = 1
        for d in shape:
            n *= d
        return n

    class P(pickle.Pickler):
        def persistent_id(self, obj):
            if isinstance(obj, Storage):
                return ("storage", FloatStorage, str(obj.key), "cpu", obj.numel)
            return None

    import collections

    sd = collections.OrderedDict()
    blobs = {}
    for i, (name, shape) in enumerate(tensors.items()):
        sd[name] = Tensor(i, shape)
        blobs[str(i)] = b"\0" * (4 * _numel(shape))
    buf = io.BytesIO()
    P(buf, protocol=2).dump({"state_dict": sd, "config": config})
    z = io.BytesIO()
    with zipfile.ZipFile(z, "w", zipfile.ZIP_STORED) as f:
        f.writestr("archive/data.pkl", buf.getvalue())
        for k, v in blobs.items():
            f.writestr(f"archive/data/{k}", v)
        f.writestr("archive/version", "3\n")
    return z.getvalue()


# ---- main ----


def main():
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    shared, repo, corpus = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3])
    fx, fmt = shared / "fixtures", shared / "fixtures" / "formats"
    max_len = json.loads((Path(__file__).parent / "max_len.json").read_text())
    out = Out(corpus, max_len)
    scratch = corpus / ".seed-scratch"
    scratch.mkdir(parents=True, exist_ok=True)

    mcaps = sorted(fx.glob("*.mcap")) + sorted(fmt.glob("*/*.mcap"))
    mcaps += sorted((repo / "examples" / "recordings").glob("*.mcap"))
    codec_seen = {}
    small_mcaps = []
    for path in mcaps:
        stem = path.stem
        schemas, channels, messages = read_mcap(path)
        raw = path.read_bytes()
        # The fixture's first bytes (damage and truncation as they are) and small ones whole.
        out.put_ctrl("mcap", f"{stem}.head", raw[: max_len["mcap"] - 8], variants=1)
        msgs = small_messages(schemas, channels, messages)
        if not msgs:
            continue
        for chunk, summary in ((None, True), ("zstd", True), ("", False), ("lz4", True)):
            f = write_mcap(schemas, channels, msgs, chunk=chunk, summary=summary)
            if f is None:
                continue
            tag = f"{stem}.{chunk or ('unchunked' if chunk is None else 'plain')}"
            out.put_ctrl("mcap", tag, f, variants=3 if chunk is None else 1)
            out.put("recording", f"{tag}.mcap", bytes([0x00]) + f)
            small_mcaps.append(f)
        # Message-level seeds.
        for cid, ch in channels.items():
            schema = schemas.get(ch[0], ("", "", b""))[0]
            kind = kind_of(schema)
            if kind is None:
                continue
            ser = ch[2]
            mine = [m for m in msgs if m[0] == cid]
            sel = {"packet": 0, "array": 3}[kind] | (8 if ser == "ros1" else 0)
            if schema.startswith("prophesee_event_msgs"):
                sel = 5 | (8 if ser == "ros1" else 0)
            elif schema.startswith("event_array_msgs"):
                sel = 2 | (8 if ser == "ros1" else 0)
            body = b"".join(struct.pack("<H", len(m[4])) + m[4] for m in mine)
            out.put("message", f"{stem}.{cid}", bytes([sel]) + body)
            if mine:
                n = min(250, len(mine[0][4]))
                ops = bytes([3, 3, 6, 3, 3, 5, 5, 6, 0, 7] if ser == "cdr" else [2, 2, 2, 4, 2, 2, 3, 3, 4, 0, 5])
                out.put("cdr_ros1", f"{stem}.{cid}", bytes([len(ops)]) + ops + mine[0][4][:n])
            if kind == "packet":
                for m in messages:
                    if m[0] != cid:
                        continue
                    t = trim_message(kind, ser, m[4], keep=2048)
                    if t is None or t[1] is None:
                        continue
                    enc, payload, (tb, w, h) = t[1], t[2], t[3]
                    seen = codec_seen.setdefault(enc, 0)
                    if seen >= 6:
                        break
                    codec_seen[enc] = seen + 1
                    frame = struct.pack("<QIIH", tb, w, h, len(payload)) + payload
                    target = f"codec_{enc}"
                    if target in max_len:
                        out.put_ctrl(target, f"{stem}.{seen}", frame + frame[: 18 + len(payload) // 3], variants=2)
                    if seen >= 2:
                        break

    # ROS 1 bag.
    bags = sorted(fmt.glob("*.bag"))
    for path in bags:
        conns, msgs = read_bag(path)
        raw = path.read_bytes()
        out.put_ctrl("ros1_bag", f"{path.stem}.head", raw[: max_len["ros1_bag"] - 8], variants=1)
        small = []
        for cid, time, data in msgs:
            if len([m for m in small if m[0] == cid]) >= MESSAGES_KEEP:
                continue
            t = trim_message(kind_of(conn_type(conns[cid][1])) or "packet", "ros1", data)
            small.append((cid, time, t[0] if t else data[:PAYLOAD_KEEP]))
        for comp, index in ((b"none", True), (b"bz2", True), (b"lz4", True), (b"none", False)):
            f = write_bag(conns, small, comp, index)
            if f is None:
                continue
            tag = f"{path.stem}.{comp.decode()}{'' if index else '.noindex'}"
            out.put_ctrl("ros1_bag", tag, f, variants=2)
            out.put("recording", f"{tag}.bag", bytes([0x01]) + f)

    # rosbag2: lone .db3 files, folders with .db3 or split MCAP files.
    for folder in sorted(p for p in fmt.iterdir() if (p / "metadata.yaml").is_file()):
        meta = (folder / "metadata.yaml").read_text()
        out.put("rosbag2_folder", f"{folder.name}.meta", meta.encode())
        dbs = sorted(folder.glob("*.db3"))
        parts = []
        if dbs:
            schema, cols, topics, msgs, extra = read_db3(dbs[0])
            small = []
            for mid, tid, ts, data in msgs[: MESSAGES_KEEP + 1]:
                trow = [t for t in topics if t[0] == tid]
                ser = trow[0][3] if trow else "cdr"
                kind = kind_of(trow[0][2]) if trow else None
                t = trim_message(kind or "packet", ser, data)
                small.append((mid, tid, ts, t[0] if t else data[:PAYLOAD_KEEP]))
            for order, index in (("asc", True), ("desc", False), ("asc", False)):
                db = write_db3(str(scratch / "s.db3"), schema, cols, topics, small, extra, order, index)
                tag = f"{folder.name}.{order}{'' if index else '.noindex'}"
                out.put("rosbag2_db3", tag, db)
                out.put("recording", f"{tag}.db3", bytes([0x02]) + db)
                if order == "asc" and index:
                    parts = [db]
            names = ["0.db3"]
        else:
            mc = sorted(folder.glob("*.mcap"))
            for m in mc:
                schemas, channels, messages = read_mcap(m)
                f = write_mcap(schemas, channels, small_messages(schemas, channels, messages, keep=2), chunk="zstd")
                if f is None:
                    f = write_mcap(schemas, channels, small_messages(schemas, channels, messages, keep=2), chunk="")
                parts.append(f)
            names = [f"{i}.mcap" for i in range(len(parts))]
        if not parts:
            continue
        lines = meta.splitlines()
        # relative_file_paths and files[].path name the written files (0.db3, 0.mcap, ...).
        new, in_paths, k = [], False, 0
        for line in lines:
            s = line.strip()
            if s.startswith("relative_file_paths:"):
                in_paths = True
                new.append(line)
                continue
            if in_paths and s.startswith("- "):
                new.append(line[: line.index("-") + 2] + names[min(k, len(names) - 1)])
                k += 1
                continue
            in_paths = False
            if s.startswith("- path:") or s.startswith("path:"):
                idx = sum(1 for x in new if x.strip().startswith(("- path:", "path:")))
                new.append(line[: line.index("path:") + 5] + " " + names[min(idx, len(names) - 1)])
                continue
            new.append(line)
        meta2 = "\n".join(new).encode() + b"\n"
        out.put("rosbag2_folder", folder.name, FOLDER_SEP.join([meta2] + parts))
        if not dbs and tool("zstd"):
            # compression_mode: file, the MCAP files zstd-compressed whole.
            comp = [zstd_c(p) for p in parts]
            m3 = meta2.replace(b'compression_format: ""', b"compression_format: zstd")
            m3 = m3.replace(b'compression_mode: ""', b"compression_mode: FILE")
            m3 = m3.replace(b".mcap\n", b".mcap.zstd\n")
            out.put("rosbag2_folder", folder.name + ".filezstd", FOLDER_SEP.join([m3] + comp))
    # compression_mode: message, each message a zstd frame, in a .db3.
    if tool("zstd"):
        for folder in sorted(p for p in fmt.iterdir() if (p / "metadata.yaml").is_file()):
            dbs = sorted(folder.glob("*.db3"))
            if not dbs:
                continue
            schema, cols, topics, msgs, extra = read_db3(dbs[0])
            small = []
            for mid, tid, ts, data in msgs[:2]:
                t = trim_message("packet", "cdr", data)
                small.append((mid, tid, ts, zstd_c(t[0] if t else data[:PAYLOAD_KEEP])))
            db = write_db3(str(scratch / "s.db3"), schema, cols, topics, small, extra)
            meta = (folder / "metadata.yaml").read_text()
            meta = meta.replace('compression_format: ""', "compression_format: zstd")
            meta = meta.replace('compression_mode: ""', "compression_mode: MESSAGE")
            lines = []
            for line in meta.splitlines():
                if line.strip().startswith("- path:"):
                    line = line[: line.index("path:") + 5] + " 0.db3"
                elif line.strip().startswith("- ") and line.strip().endswith(".db3"):
                    line = line[: line.index("-") + 2] + "0.db3"
                lines.append(line)
            out.put("rosbag2_folder", folder.name + ".msgzstd", FOLDER_SEP.join(["\n".join(lines).encode() + b"\n", db]))
            break

    # Prophesee RAW and DAT: the header and the first data words.
    props = sorted(fmt.glob("*.raw")) + sorted(fmt.glob("*.dat"))
    props += sorted((repo / "examples" / "recordings").glob("*.raw"))
    for path in props:
        raw = path.read_bytes()
        # Where the data start: after `% end`, or after the last `%` line.
        i = 0
        while i < len(raw) and raw[i : i + 1] == b"%":
            j = raw.find(b"\n", i)
            if j < 0:
                break
            i = j + 1
        for keep in (64, 2048, 16384):
            cut = raw[: i + keep]
            out.put_ctrl("prophesee", f"{path.stem}.{keep}", cut, variants=2)
        ext = 0x04 if path.suffix == ".dat" else 0x03
        out.put("recording", f"{path.stem}.{path.suffix[1:]}", bytes([ext | 0x20]) + raw[: i + 4096])
    # EVT 2.1 (not among the fixtures): the EVT 3.0 file's header naming EVT 2.1, with 8-byte
    # words made from its first data bytes.
    for path in sorted(fmt.glob("evt3_vga.raw")):
        raw = path.read_bytes()
        i = raw.find(b"% end\n")
        if i > 0:
            head = raw[:i].replace(b"format EVT3", b"format EVT21").replace(b"evt 3.0", b"evt 2.1")
            out.put_ctrl("prophesee", "evt21", head + b"% end\n" + raw[i + 6 : i + 6 + 4096], variants=2)

    # AEDAT4.
    for path in sorted(fmt.glob("*.aedat4")):
        raw = path.read_bytes()
        out.put_ctrl("aedat4", f"{path.stem}.head", raw[: max_len["aedat4"] - 8], variants=1)
        for k, s in enumerate(small_aedat4(path)):
            out.put_ctrl("aedat4", f"{path.stem}.small{k}", s, variants=2)
            out.put("recording", f"{path.stem}.small{k}.aedat4", bytes([0x05]) + s)

    # HDF5: the whole files (chunked and compressed ones do not shrink without an HDF5
    # writer), and the contiguous MVSEC-style file cut to a few rows.
    for path in sorted(fmt.glob("*.h5")) + sorted(fmt.glob("*.hdf5")):
        raw = path.read_bytes()
        out.put("hdf5", path.name, raw)
        out.put("recording", path.name, bytes([0x06 | 0x20]) + raw)
        events = json.loads((fmt / "EXPECTED.json").read_text())["files"].get(path.name, {})
        for topic in events.get("topics", []):
            for keep in (1, 40):
                small = shrink_contiguous_hdf5(raw, topic.get("events", 0), 32, keep)
                if small is not None:
                    out.put("hdf5", f"{path.stem}.{keep}rows", small)
                    out.put("recording", f"{path.stem}.{keep}rows.hdf5", bytes([0x06 | 0x20]) + small)
                    out.put("recording", f"{path.stem}.{keep}rows.size.hdf5", bytes([0x16]) + small)

    # Blosc buffers: the DSEC file's own chunks (found by their headers), and zlib ones
    # written here (one block split into per-byte streams, and not split).
    for path in sorted(fmt.glob("*.h5")):
        raw = path.read_bytes()
        found = 0
        for i in range(len(raw) - 16):
            ver, vcodec, flags, typesize = raw[i : i + 4]
            nbytes, blocksize, cbytes = struct.unpack_from("<III", raw, i + 4)
            if ver not in (1, 2) or flags >> 5 != 4 or typesize not in (1, 2, 4, 8):
                continue
            if not (16 < cbytes <= min(len(raw) - i, max_len["blosc"] - 4)) or not (0 < blocksize <= nbytes <= 1 << 24):
                continue
            out.put("blosc", f"{path.stem}.{i}", struct.pack("<I", nbytes) + raw[i : i + cbytes])
            found += 1
            if found == 8:
                break
    import array

    data = array.array("I", [i * 7 for i in range(512)]).tobytes()
    n = len(data)
    for flags, split in ((0x01, True), (0x04 | 0x10, False), (0x00 | 0x10, False), (0x02, False)):
        flags |= 3 << 5
        if flags & 0x02:
            body = data
            block = b""
        else:
            shuffled = bytes(data[j * 4 + b] for b in range(4) for j in range(n // 4)) if flags & 0x01 else data
            streams = [shuffled[k * (n // 4) : (k + 1) * (n // 4)] for k in range(4)] if split else [shuffled]
            block = b"".join(struct.pack("<i", len(c)) + c for c in (zlib.compress(s_) for s_ in streams))
            body = struct.pack("<i", 16 + 4) + block
        buf = bytes([2, 1, flags, 4]) + struct.pack("<III", n, n, 16 + len(body)) + body
        out.put("blosc", f"zlib.{flags:02x}", struct.pack("<I", n) + buf)

    # Depth images.
    for h, w in ((2, 3), (4, 4), (0, 5)):
        f32 = array.array("f", [1.5 + i for i in range(h * w)]).tobytes()
        u16 = array.array("H", [i * 100 for i in range(h * w)]).tobytes()
        for enc, data in ((b"32FC1", f32), (b"16UC1", u16), (b"mono16", u16), (b"rgb8", bytes(h * w * 3))):
            out.put("depth_image", f"cdr.{h}x{w}.{enc.decode()}", image_cdr(h, w, enc, data))
            out.put("depth_image", f"ros1.{h}x{w}.{enc.decode()}", image_ros1(h, w, enc, data))
            out.put("depth_image", f"ros1.{h}x{w}.{enc.decode()}.be", image_ros1(h, w, enc, data + b"\0\0", be=1, step=len(data) // max(h, 1)))

    # Checkpoints: the repository's demo weights (cut), small safetensors and torch zips.
    for path in sorted((repo / "weights").glob("*.safetensors")):
        raw = path.read_bytes()
        hl = struct.unpack_from("<Q", raw, 0)[0]
        out.put("checkpoint", path.name + ".head", raw[: 8 + hl + 1024])
    cfg = {"model": {"embed_dim": 6, "depth": [1, 1, 1, 1], "num_heads": [2, 3, 4, 6], "window_size": 2, "patch_size": 4, "num_decoders": 4}}
    for dtype in ("F32", "F16", "BF16", "F64", "I64"):
        t = tiny_ereformer_tensors(dtype=dtype)
        out.put("checkpoint", f"tiny.{dtype}.safetensors", safetensors(t, {"config": json.dumps(cfg)}))
    out.put("checkpoint", "tiny.nometa.safetensors", safetensors(tiny_ereformer_tensors()))
    shapes = {
        "transformerrecurrent." + k: v[1] for k, v in tiny_ereformer_tensors().items()
    }
    try:
        out.put("checkpoint", "tiny.pth.tar", torch_zip(shapes, cfg))
        out.put("checkpoint", "tiny.noconfig.pth.tar", torch_zip(dict(list(shapes.items())[:3]), {"lr": 0.1}))
    except Exception as e:  # the pickle trick depends on the Python version
        print(f"seed.py: no .pth.tar seed ({e})", file=sys.stderr)

    # Configurations: NUL-separated own / file / overrides / shape bytes.
    presets = [
        {"embed_dim": 96, "depth": [2, 2, 6, 2], "num_heads": [3, 6, 12, 24], "window_size": 7},
        {"embed_dim": 96, "depths": [2, 2, 18, 2], "num_heads": [3, 6, 12, 24], "window_size": 7, "in_chans": 3, "patch_size": 4, "num_decoders": 4},
        {"embed_dim": 6, "depth": [2, 2, 2, 2], "num_heads": [2, 3, 4, 6], "window_size": 7, "img_size": 224, "pretrained": False},
    ]
    shape_bytes = bytes([6, 3, 4, 4, 2, 2, 2, 2, 169, 2, 169, 3, 169, 4, 169, 6])
    for i, p in enumerate(presets):
        j = json.dumps(p).encode()
        out.put("model_config", f"preset{i}.own", j + b"\0\0\0" + shape_bytes)
        out.put("model_config", f"preset{i}.file", b"\0" + json.dumps({"model": p}).encode() + b"\0" + b'{"window_size": 7}' + b"\0" + shape_bytes)
    out.put("model_config", "derived", b"\0\0\0" + shape_bytes)

    # Recording: the small files above already, plus whole small fixtures.
    for path in sorted(fx.glob("error_*.mcap")):
        out.put("recording", path.name, bytes([0x00]) + path.read_bytes())

    shutil.rmtree(scratch, ignore_errors=True)
    for t in sorted(max_len):
        print(f"{t:16} {out.counts.get(t, 0):4} seeds")


if __name__ == "__main__":
    main()
