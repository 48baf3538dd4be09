"""Salvaging recordings cut off before they were closed: no ROS install needed.

A ROS 1 bag is indexed when `rosbag record` closes it; one killed mid-recording (battery, crash)
has no index and no reader opens it. An MCAP file gets its summary and footer at close, too.
`reindex_ros1_bag` and `reindex_mcap` scan the records in file order and write every complete
message (byte for byte, with its connection's type and definition) to a new, readable bag,
including the messages of a last, partly written chunk where its compression allows (none, LZ4,
zstd; bz2 decodes only whole blocks). `vrlpap bag-reindex` runs them.
"""

from __future__ import annotations

import os
import shutil
import struct
from collections.abc import Iterator
from pathlib import Path

from vrlpap_jax.io.bags import BagError

# --------------------------------------------------------------------------- ROS 1

ROS1_MAGIC = b"#ROSBAG V2.0\n"
OP_MESSAGE, OP_BAG_HEADER, OP_CHUNK, OP_CONNECTION = 0x02, 0x03, 0x05, 0x07


def _ros1_records(buf: bytes, pos: int = 0, partial: bool = False) -> Iterator[tuple[dict[bytes, bytes], bytes]]:
    """(header fields, data) of each complete ROS 1 record in buf[pos:]; stops at the first
    incomplete one (a truncated file), which is yielded with the data there is when `partial`."""
    n = len(buf)
    while pos + 4 <= n:
        (hlen,) = struct.unpack_from("<I", buf, pos)
        if pos + 8 + hlen > n:
            return
        header = buf[pos + 4: pos + 4 + hlen]
        (dlen,) = struct.unpack_from("<I", buf, pos + 4 + hlen)
        start = pos + 8 + hlen
        cut = start + dlen > n
        if cut and not partial:
            return
        fields, p = {}, 0
        while p + 4 <= hlen:
            (flen,) = struct.unpack_from("<I", header, p)
            key, sep, value = header[p + 4: p + 4 + flen].partition(b"=")
            if not sep or p + 4 + flen > hlen:
                return  # garbage: the rest of the file cannot be trusted
            fields[key] = value
            p += 4 + flen
        yield fields, buf[start: start + dlen]
        if cut:
            return
        pos = start + dlen


def _decompress_partial(data: bytes, compression: bytes) -> bytes:
    """A chunk's records; a chunk cut off by truncation yields what decompresses."""
    if compression == b"none":
        return data
    if compression == b"bz2":
        import bz2

        return bz2.BZ2Decompressor().decompress(data)
    if compression == b"lz4":
        import lz4.frame

        return lz4.frame.LZ4FrameDecompressor().decompress(data)
    raise BagError(f"chunk compression {compression.decode(errors='replace')!r} is not supported")


def reindex_ros1_bag(src: str | os.PathLike, dst: str | os.PathLike) -> dict:  # noqa: C901  # one pass over the records, one branch per record op
    """Rewrites the readable part of a ROS 1 bag (e.g. one cut off while recording, which has no
    index) as a new, indexed bag at `dst` that any reader opens. Returns counts of what was kept.

    Reads the chunks in file order and keeps every complete connection and message record,
    including those of a last, partly written chunk. Like `rosbag reindex`, without ROS.
    """
    from rosbags.rosbag1 import Writer

    src, dst = Path(src), Path(dst)
    buf = src.read_bytes()
    if not buf.startswith(ROS1_MAGIC):
        raise BagError(f"{src}: not a ROS 1 bag (no '#ROSBAG V2.0' magic)")
    if dst.exists():
        raise BagError(f"{dst}: already exists")
    connections: dict[int, dict[bytes, bytes]] = {}
    kept: dict[int, object] = {}
    stats = {"chunks": 0, "messages": 0, "connections": 0, "bytes_read": len(buf)}
    tmp = dst.with_name(f".{dst.name}.tmp")
    tmp.unlink(missing_ok=True)
    records = list(_ros1_records(buf, len(ROS1_MAGIC), partial=True))
    chunks = [(f, d) for f, d in records if f.get(b"op") == bytes([OP_CHUNK])]
    writer = Writer(tmp)
    compression = chunks[0][0].get(b"compression", b"none") if chunks else b"none"
    if compression in (b"bz2", b"lz4"):  # keep the source's chunk compression
        writer.set_compression(Writer.CompressionFormat[compression.decode().upper()])
    try:
        with writer:
            for fields, data in chunks:
                stats["chunks"] += 1
                try:
                    inner = _decompress_partial(data, fields.get(b"compression", b"none"))
                except (OSError, EOFError, RuntimeError, ValueError):
                    continue  # an undecodable (truncated) last chunk
                for rec, payload in _ros1_records(inner):
                    op = rec.get(b"op")
                    if op == bytes([OP_CONNECTION]):
                        cid = struct.unpack("<I", rec[b"conn"])[0]
                        connections[cid] = dict(_connection_fields(payload))
                        connections[cid][b"topic"] = rec.get(b"topic", connections[cid].get(b"topic", b""))
                    elif op == bytes([OP_MESSAGE]):
                        cid = struct.unpack("<I", rec[b"conn"])[0]
                        if cid not in connections:
                            continue  # its connection record was lost
                        if cid not in kept:
                            c = connections[cid]
                            pkg, _, name = c.get(b"type", b"").decode().partition("/")
                            kept[cid] = writer.add_connection(
                                c[b"topic"].decode(), f"{pkg}/msg/{name}",
                                msgdef=c.get(b"message_definition", b"").decode(),
                                md5sum=c.get(b"md5sum", b"").decode(),
                                callerid=c[b"callerid"].decode() if b"callerid" in c else None,
                                latching=int(c[b"latching"]) if c.get(b"latching", b"").isdigit() else None)
                        sec, nsec = struct.unpack("<II", rec[b"time"])
                        writer.write(kept[cid], sec * 1_000_000_000 + nsec, payload)
                        stats["messages"] += 1
        stats["connections"] = len(kept)
        if not stats["messages"]:
            raise BagError(f"{src}: no complete message records found; nothing to reindex")
        os.replace(tmp, dst)
    finally:
        tmp.unlink(missing_ok=True)
    return stats


def _connection_fields(payload: bytes) -> Iterator[tuple[bytes, bytes]]:
    """The name=value fields of a connection record's data (topic, type, md5sum, message_definition...)."""
    p = 0
    while p + 4 <= len(payload):
        (flen,) = struct.unpack_from("<I", payload, p)
        key, _, value = payload[p + 4: p + 4 + flen].partition(b"=")
        yield key, value
        p += 4 + flen


# --------------------------------------------------------------------------- MCAP

MCAP_MAGIC = b"\x89MCAP0\r\n"
MCAP_SCHEMA, MCAP_CHANNEL, MCAP_MESSAGE, MCAP_CHUNK = 0x03, 0x04, 0x05, 0x06


def _mcap_records(buf: bytes, pos: int, partial: bool = False) -> Iterator[tuple[int, bytes]]:
    """(opcode, content) of each complete MCAP record from buf[pos:]; the first incomplete one
    ends the scan (yielded with what there is when `partial`)."""
    while pos + 9 <= len(buf):
        op, (size,) = buf[pos], struct.unpack_from("<Q", buf, pos + 1)
        end = pos + 9 + size
        if end > len(buf):
            if partial:
                yield op, buf[pos + 9:]
            return
        yield op, buf[pos + 9: end]
        pos = end


def _mcap_string(rec: bytes, pos: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", rec, pos)
    return rec[pos + 4: pos + 4 + n].decode(), pos + 4 + n


def _mcap_chunk_records(content: bytes) -> bytes:
    """The records of a Chunk record (whole, or cut off: then what decompresses)."""
    pos = 8 + 8 + 8 + 4  # start time, end time, uncompressed size, crc
    compression, pos = _mcap_string(content, pos)
    (size,) = struct.unpack_from("<Q", content, pos)
    data = content[pos + 8: pos + 8 + size]
    if compression == "":
        return data
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.LZ4FrameDecompressor().decompress(data)
    if compression == "zstd":
        try:
            from compression import zstd  # Python >= 3.14
        except ImportError:
            from backports import zstd  # what rosbags uses before 3.14

        return zstd.ZstdDecompressor().decompress(data)
    raise BagError(f"MCAP chunk compression {compression!r} is not supported")


def reindex_mcap(src: str | os.PathLike, dst: str | os.PathLike) -> dict:  # noqa: C901, PLR0915  # one pass over the records, one branch per record op
    """Rewrites the readable part of a ROS 2 MCAP file (e.g. one cut off while recording: no
    summary, no footer) as a new ROS 2 bag directory at `dst`. Returns counts of what was kept.

    Scans the records in file order (schemas, channels, messages, inside chunks or not), keeping
    every complete message, including those of a last, partly written chunk.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    src, dst = Path(src), Path(dst)
    buf = src.read_bytes()
    if not buf.startswith(MCAP_MAGIC):
        raise BagError(f"{src}: not an MCAP file (no MCAP magic)")
    if dst.exists():
        raise BagError(f"{dst}: already exists")
    schemas: dict[int, tuple[str, str, str]] = {}
    channels: dict[int, tuple[str, int, str]] = {}
    kept: dict[int, object] = {}
    stats = {"chunks": 0, "messages": 0, "connections": 0, "bytes_read": len(buf)}
    fallback = get_typestore(Stores.ROS2_HUMBLE)
    tmp = dst.with_name(f".{dst.name}.tmp")
    if tmp.exists():
        shutil.rmtree(tmp)

    def connection(writer, cid: int):
        topic, schema_id, encoding = channels[cid]
        name, schema_encoding, text = schemas.get(schema_id, ("", "", ""))
        if schema_encoding == "ros2msg" and text:
            store = get_typestore(Stores.EMPTY)
            store.register(get_types_from_msg(text, name))
            return writer.add_connection(topic, name, msgdef=text, rihs01=store.hash_rihs01(name),
                                         serialization_format=encoding)
        return writer.add_connection(topic, name, typestore=fallback, serialization_format=encoding)

    def handle(writer, op: int, rec: bytes) -> None:
        if op == MCAP_SCHEMA:
            (sid,) = struct.unpack_from("<H", rec, 0)
            name, pos = _mcap_string(rec, 2)
            encoding, pos = _mcap_string(rec, pos)
            (n,) = struct.unpack_from("<I", rec, pos)
            schemas[sid] = (name, encoding, rec[pos + 4: pos + 4 + n].decode())
        elif op == MCAP_CHANNEL:
            cid, sid = struct.unpack_from("<HH", rec, 0)
            topic, pos = _mcap_string(rec, 4)
            encoding, _ = _mcap_string(rec, pos)
            channels[cid] = (topic, sid, encoding)
        elif op == MCAP_MESSAGE:
            (cid,), (log_time,) = struct.unpack_from("<H", rec, 0), struct.unpack_from("<Q", rec, 6)
            if cid not in channels:
                return  # its channel record was lost
            if cid not in kept:
                try:
                    kept[cid] = connection(writer, cid)
                except Exception:  # an unknown message type without a usable schema: its messages are lost
                    kept[cid] = None
            if kept[cid] is not None:
                writer.write(kept[cid], log_time, rec[22:])
                stats["messages"] += 1

    try:
        with Writer(tmp, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
            for op, content in _mcap_records(buf, len(MCAP_MAGIC), partial=True):
                if op != MCAP_CHUNK:
                    handle(writer, op, content)
                    continue
                stats["chunks"] += 1
                try:
                    inner = _mcap_chunk_records(content)
                except (BagError, struct.error, ValueError, OSError, EOFError, RuntimeError):
                    continue  # an undecodable (truncated) last chunk
                for inner_op, rec in _mcap_records(inner, 0):
                    handle(writer, inner_op, rec)
        stats["connections"] = sum(1 for c in kept.values() if c is not None)
        if not stats["messages"]:
            raise BagError(f"{src}: no complete message records found; nothing to reindex")
        os.replace(tmp, dst)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return stats


def reindex_bag(src: str | os.PathLike, dst: str | os.PathLike) -> dict:
    """`reindex_ros1_bag` for a .bag file, `reindex_mcap` for an .mcap file."""
    suffix = Path(src).suffix
    if suffix == ".bag":
        return reindex_ros1_bag(src, dst)
    if suffix == ".mcap":
        return reindex_mcap(src, dst)
    raise BagError(f"{src}: bag-reindex reads ROS 1 .bag and ROS 2 .mcap files (a .db3 left without its "
                   "metadata.yaml reads as it is: pass the .db3 file to bag-info/import-bag)")
