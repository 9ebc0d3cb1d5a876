"""rosbags' internals that the zero-copy readers use, pinned to the locked rosbags version.

`pipeline.io.mcap` and `pipeline.io.ros1` are the only modules that touch rosbags beyond its
public reader and writers (their docstrings list what they use): private attributes of its
readers, its index tuples, its chunk decoder ``msgsrc``, and the byte layout of the formats.
rosbags does not promise any of these across versions. These tests fail loudly, saying what to
re-verify, when

- the installed rosbags is not the version of ``requirements.lock``, or the lock names a version
  other than `VERIFIED` (the one these internals were last checked against): re-verify, then
  update `VERIFIED`;
- any internal used is gone or has other fields, signature or meaning.

The behaviour (same messages in the same order as rosbags' own reader, every storage variant) is
tested in ``test_io_bags.py``, ``test_io_mcap.py`` and ``test_io_ros1_real.py``.
"""

import importlib.metadata
import inspect
import re
import struct
from pathlib import Path

import numpy as np

from pipeline.io import mcap as zc_mcap
from pipeline.io import ros1 as zc_ros1
from pipeline.io.bags import open_bags, read_messages
from pipeline.sim.bagwriter import BagWriter

#: The rosbags version whose internals pipeline/io/mcap.py and pipeline/io/ros1.py were checked
#: against (its source: rosbags/rosbag2/storage_mcap.py, rosbag2/reader.py, rosbag1/reader.py,
#: highlevel/anyreader.py).
VERIFIED = "0.11.9"
LOCK = Path(__file__).resolve().parents[1] / "requirements.lock"
REVERIFY = (
    "re-verify every rosbags internal listed in the docstrings of pipeline/io/mcap.py and "
    "pipeline/io/ros1.py against the installed rosbags' source (and run tests/test_io_bags.py, "
    "tests/test_io_mcap.py, tests/test_io_ros1_real.py), then set VERIFIED in "
    "tests/test_rosbags_pin.py"
)
T0 = 1_700_000_000 * 10**9


def _locked_version() -> str:
    m = re.search(r"^rosbags==(\S+)\s*$", LOCK.read_text(encoding="utf-8"), re.M)
    assert m, f"{LOCK}: no 'rosbags==<version>' line"
    return m.group(1)


def _fields(obj) -> tuple:
    return tuple(getattr(obj, "_fields", ()))


def _params(fn) -> list[str]:
    return list(inspect.signature(fn).parameters)


def test_installed_rosbags_is_the_locked_and_verified_version():
    locked = _locked_version()
    installed = importlib.metadata.version("rosbags")
    import rosbags

    declared = getattr(rosbags, "__version__", installed)  # rosbags 0.11 has no __version__
    assert installed == declared == locked, (
        f"rosbags {installed} is installed, requirements.lock pins {locked}: install the lock "
        f"(make venv), or, for an upgrade, {REVERIFY}"
    )
    assert locked == VERIFIED, (
        f"requirements.lock pins rosbags {locked}, but the zero-copy readers were verified against "
        f"{VERIFIED}: {REVERIFY}"
    )


def test_mcap_internals_exist_with_the_fields_and_signatures_used():
    from rosbags.highlevel import AnyReader
    from rosbags.interfaces import Connection
    from rosbags.rosbag2 import reader as r2
    from rosbags.rosbag2 import storage_mcap as sm

    what = "pipeline/io/mcap.py (mcap_parts, _chunk_views, _storage_messages, chunk_table)"
    assert hasattr(r2, "DirectoryReader") and hasattr(sm, "McapReader"), (
        f"rosbags.rosbag2.reader.DirectoryReader / storage_mcap.McapReader gone: {what}; {REVERIFY}"
    )
    need = {
        "message_start_time",
        "message_end_time",
        "chunk_start_offset",
        "chunk_length",
        "message_index_offsets",
        "message_index_length",
        "compression",
        "compressed_size",
        "uncompressed_size",
        "channel_count",
    }
    assert need <= set(_fields(sm.ChunkInfo)), (
        f"storage_mcap.ChunkInfo lacks {sorted(need - set(_fields(sm.ChunkInfo)))}: {what}; {REVERIFY}"
    )
    assert _params(sm.msgsrc) == ["chunk", "channel_map", "start", "stop", "bio"], (
        f"storage_mcap.msgsrc{inspect.signature(sm.msgsrc)}: _storage_messages calls it positionally; {REVERIFY}"
    )
    # heapq.merge of msgsrc and _chunk_views relies on (log time, chunk offset, connection, data)
    assert _fields(sm.Msg) == ("timestamp", "offset", "connection", "data"), (
        f"storage_mcap.Msg is {_fields(sm.Msg)}: _storage_messages merges it with its own tuples; {REVERIFY}"
    )
    assert "crc" in _params(sm.decompress), (
        f"storage_mcap.decompress{inspect.signature(sm.decompress)} no longer checks a CRC: "
        f"ChunkCrcCheck leaves compressed chunks to it; {REVERIFY}"
    )
    assert {"id", "topic", "msgtype", "owner"} <= set(_fields(Connection)), (
        f"rosbags.interfaces.Connection is {_fields(Connection)}; {REVERIFY}"
    )
    assert "default_typestore" in _params(AnyReader.__init__), f"AnyReader{inspect.signature(AnyReader.__init__)}"


def test_mcap_internals_and_byte_offsets_on_a_written_file(tmp_path):
    from rosbags.rosbag2.reader import DirectoryReader
    from rosbags.rosbag2.storage_mcap import McapReader

    with BagWriter(tmp_path / "rec", "ros2-mcap") as w:
        for k in range(5):
            w.add_image("/c", T0 + k * 10**7, np.full((8, 10), k, np.uint8))
            w.add_range("/r", T0 + k * 10**7, 1.0 + k, 0.1, 10.0)
    with open_bags(w.paths) as reader:
        assert hasattr(reader, "readers") and reader.is2, f"AnyReader.readers gone; {REVERIFY}"
        d = getattr(reader.readers[0], "storage", None)
        assert isinstance(d, DirectoryReader), (
            f"rosbag2.Reader.storage is {type(d).__name__}, expected DirectoryReader: mcap_parts; {REVERIFY}"
        )
        assert hasattr(d.metadata, "compression_mode") and isinstance(d.storages, list), (
            f"DirectoryReader.metadata.compression_mode / .storages: mcap_parts; {REVERIFY}"
        )
        st = d.storages[0]
        assert isinstance(st, McapReader) and st.chunks and st.bio is not None and st.connections, (
            f"McapReader.chunks / .bio / .connections: mcap_parts, _chunk_views; {REVERIFY}"
        )
        parts = zc_mcap.mcap_parts(reader)
        assert parts is not None, f"mcap_parts no longer recognises an indexed MCAP bag; {REVERIFY}"
        data = Path(st.path).read_bytes()
        for c in st.chunks:
            at = c.chunk_start_offset
            assert data[at] == 0x06, f"ChunkInfo.chunk_start_offset {at} is not a Chunk record; {REVERIFY}"
            (size,) = struct.unpack_from("<Q", data, at + zc_mcap.RECORD_HEAD + 16)
            (n_comp,) = struct.unpack_from("<I", data, at + zc_mcap.CHUNK_CRC_AT + 4)
            (n_rec,) = struct.unpack_from("<Q", data, at + zc_mcap.CHUNK_CRC_AT + 8 + n_comp)
            assert (size, n_comp, n_rec) == (c.uncompressed_size, len(c.compression), c.uncompressed_size), (
                f"MCAP chunk layout (CHUNK_CRC_AT, CHUNK_RECORDS_AT in pipeline/io/mcap.py) or ChunkInfo; {REVERIFY}"
            )
            rec0 = at + zc_mcap.CHUNK_RECORDS_AT + n_comp
            # _chunk_views maps the whole record and the message index records right after it
            assert c.chunk_length == zc_mcap.CHUNK_RECORDS_AT + n_comp + n_rec, (
                f"ChunkInfo.chunk_length is not the length of the whole chunk record; {REVERIFY}"
            )
            assert data[rec0] in (0x03, 0x04, 0x05), f"first record of a chunk at {rec0}; {REVERIFY}"
            idx = at + c.chunk_length
            assert all(idx <= off < idx + c.message_index_length for off in c.message_index_offsets.values()), (
                f"the message index records do not follow their chunk (_chunk_views maps both); {REVERIFY}"
            )
            for cid, off in c.message_index_offsets.items():
                assert data[off] == 0x07 and struct.unpack_from("<H", data, off + zc_mcap.RECORD_HEAD)[0] == cid, (
                    f"ChunkInfo.message_index_offsets[{cid}] = {off} is not its MessageIndex record; {REVERIFY}"
                )
        conns = list(reader.connections)
        ours = [(c.topic, t, bytes(raw)) for c, t, raw in read_messages(reader, conns)]
        ref = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages(connections=conns)]
        assert ours == ref and len(ours) == 10, f"zero-copy MCAP messages differ from rosbags'; {REVERIFY}"


def test_ros1_internals_exist_with_the_fields_used(tmp_path):
    from rosbags.rosbag1 import reader as r1

    what = "pipeline/io/ros1.py (part_messages, has_bz2_chunks, has_compressed_chunks)"
    assert set(getattr(r1, "decompressors", {})) >= {"none", "bz2", "lz4"}, (
        f"rosbags.rosbag1.reader.decompressors: {what}; {REVERIFY}"
    )
    # heapq.merge of the connections' index lists relies on this order: time, chunk, offset
    assert _fields(r1.IndexData) == ("time", "chunk_pos", "offset"), (
        f"rosbag1.reader.IndexData is {_fields(r1.IndexData)}: {what}; {REVERIFY}"
    )
    assert {"datasize", "datapos", "decompressor"} <= set(_fields(r1.Chunk)), (
        f"rosbag1.reader.Chunk is {_fields(r1.Chunk)}: {what}; {REVERIFY}"
    )
    with BagWriter(tmp_path / "rec.bag", "ros1") as w:
        for k in range(5):
            w.add_image("/c", T0 + k * 10**7, np.full((8, 10), k, np.uint8))
            w.add_range("/r", T0 + k * 10**7, 1.0 + k, 0.1, 10.0)
    with open_bags(w.paths) as reader:
        rd = reader.readers[0]
        assert isinstance(rd.indexes, dict) and isinstance(rd.chunks, dict) and rd.bio is not None, (
            f"rosbag1.Reader.indexes / .chunks / .bio: {what}; {REVERIFY}"
        )
        for c in rd.connections:
            for e in rd.indexes[c.id]:
                assert isinstance(e, r1.IndexData) and e.chunk_pos in rd.chunks, (
                    f"rosbag1.Reader.indexes entries / chunks keys: {what}; {REVERIFY}"
                )
        assert all(ch.decompressor is r1.decompressors["none"] for ch in rd.chunks.values()), (
            f"uncompressed chunks no longer carry decompressors['none']: {what}; {REVERIFY}"
        )
        assert not zc_ros1.has_bz2_chunks(reader) and not zc_ros1.has_compressed_chunks(w.paths[0])
        conns = list(reader.connections)
        ours = [(c.topic, t, bytes(raw)) for c, t, raw in read_messages(reader, conns)]
        ref = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages(connections=conns)]
        assert ours == ref and len(ours) == 10, f"zero-copy ROS 1 messages differ from rosbags'; {REVERIFY}"
