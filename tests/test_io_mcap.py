"""MCAP files as other writers write them: rosbags' writer is not what a recorder uses.

Each test rewrites a bag that rosbags wrote with Foxglove's reference writer (the `mcap`
package), with the options rosbag2's ``--storage-config-file`` can ask for (``noMessageIndex``,
``noChunkCRC``, ``chunkSize``, ``compression``), and reads it back through the pipeline's
readers: the messages must be those of the original, in the same order.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from pipeline.io import bags
from pipeline.io.bags import iter_images, read_ranges
from pipeline.sim.bagwriter import BagWriter

mcap_writer = pytest.importorskip("mcap.writer")
from mcap.reader import make_reader  # noqa: E402

T0 = 1_700_000_000_000_000_000
DT = 10_000_000
#: stamps stored out of order, with a repeat, as recorders may store them
ORDER = [0, 2, 1, 2, 4, 3, 5, 6, 5, 8, 7, 9, 10, 11]


def frame(k):
    img = np.zeros((48, 64), np.uint8)
    img[k % 48, :] = 200
    img[:, (3 * k) % 64] = 100
    return img


def original(tmp_path):
    """A ROS 2 MCAP bag written by rosbags: images and ranges, stamps out of order, receive
    times in storage order (as a recorder writes them)."""
    p = tmp_path / "orig"
    with BagWriter(p, "ros2-mcap") as w:
        for j, k in enumerate(ORDER):
            w.add_image("/c", T0 + k * DT, frame(k), receive_ns=T0 + j * DT + 10**6)
            w.add_range("/r", T0 + k * DT, 1.0 + k, 0.1, 100.0, receive_ns=T0 + j * DT + 2 * 10**6)
    return p


def rewrite(src_dir, dst_dir, **options):
    """The bag folder ``src_dir`` rewritten by the reference MCAP writer with ``options``
    (`mcap.writer.Writer` keyword arguments), message for message in storage order; the
    rosbag2 ``metadata.yaml`` is kept (it names the file, which keeps its name)."""
    shutil.copytree(src_dir, dst_dir)
    (src,) = src_dir.glob("*.mcap")
    dst = dst_dir / src.name
    with src.open("rb") as fi, dst.open("wb") as fo:
        reader = make_reader(fi)
        w = mcap_writer.Writer(fo, **options)
        w.start(profile="ros2", library="mcap-python (test rewrite)")
        schemas, channels = {}, {}
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id], dict(channel.metadata)
                )
            w.add_message(channels[channel.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        w.finish()
    return dst_dir


IT = mcap_writer.IndexType
CT = mcap_writer.CompressionType
NO_MESSAGE_INDEX = IT.CHUNK | IT.ATTACHMENT | IT.METADATA
VARIANTS = {
    "no-message-index": dict(compression=CT.NONE, index_types=NO_MESSAGE_INDEX),
    "no-message-index-small-chunks": dict(compression=CT.NONE, index_types=NO_MESSAGE_INDEX, chunk_size=4096),
    "no-message-index-zstd": dict(compression=CT.ZSTD, index_types=NO_MESSAGE_INDEX),
    "no-message-index-lz4": dict(compression=CT.LZ4, index_types=NO_MESSAGE_INDEX, chunk_size=4096),
    "no-crc": dict(compression=CT.NONE, enable_crcs=False, chunk_size=4096),
    "zstd-no-crc": dict(compression=CT.ZSTD, enable_crcs=False, chunk_size=4096),
    "crc": dict(compression=CT.NONE, chunk_size=4096),
    "unchunked": dict(use_chunking=False),
}


def _read_all(paths, topics, lo=None, hi=None):
    with bags.open_bags(paths) as reader:
        conns = [c for c in reader.connections if c.topic in topics]
        return [(c.topic, t, bytes(raw)) for c, t, raw in bags.read_messages(reader, conns, lo, hi)]


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_reference_writer_variants_read_as_the_original(tmp_path, variant):
    orig = original(tmp_path)
    bag = rewrite(orig, tmp_path / variant, **VARIANTS[variant])
    with bags.open_bags([orig]) as reader:  # the original through rosbags' own reader
        conns = [c for c in reader.connections if c.topic in ("/c", "/r")]
        ref = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages(connections=conns)]
    assert len(ref) == 2 * len(ORDER)
    assert _read_all([bag], ("/c", "/r")) == ref
    # a receive-time window
    lo, hi = T0 + 3 * DT, T0 + 8 * DT
    assert _read_all([bag], ("/c",), lo, hi) == [m for m in ref if m[0] == "/c" and lo <= m[1] < hi]
    # what the stages read: images in stamp order without repeats, every range
    got = list(iter_images([bag], "/c"))
    assert [s for s, _ in got] == [T0 + k * DT for k in sorted(set(ORDER))]
    for s, img in got:
        np.testing.assert_array_equal(img, frame((s - T0) // DT))
    r = read_ranges([bag], "/r")
    np.testing.assert_array_equal(r.stamp_ns, [T0 + k * DT for k in sorted(set(ORDER))])
    np.testing.assert_array_equal(r.range_m, [1.0 + k for k in sorted(set(ORDER))])
    # the stamp span used to plan the chunks
    with bags.open_bags([bag]) as reader:
        span = (int(reader.start_time), int(reader.end_time))
    want = None if variant == "unchunked" else (T0, T0 + max(ORDER) * DT)  # None: plan on receive times
    assert bags.image_stamp_span_ns([bag], ["/c"], span) == want


def test_chunks_without_crc_are_counted_not_silently_trusted(tmp_path):
    """The damage check knows which chunks it cannot check: ``ChunkCrcCheck.unchecked``."""
    orig = original(tmp_path)
    for variant, expect_checked in (("crc", True), ("no-crc", False), ("zstd-no-crc", False)):
        bag = rewrite(orig, tmp_path / variant, **VARIANTS[variant])
        (f,) = bag.glob("*.mcap")
        chk = bags.ChunkCrcCheck(f)
        data = f.read_bytes()
        for a in range(0, len(data), 1000):
            chk.update(a, data[a : a + 1000])
        n = len(chk.chunks) + chk.unchecked
        assert n > 1
        if expect_checked:
            assert chk.checked == n and chk.unchecked == 0
        else:
            assert chk.checked == 0 and chk.unchecked == n


@pytest.mark.parametrize(
    "variant,note",
    [
        ("no-message-index-zstd", "no message index records"),
        ("zstd-no-crc", "without CRC: damage there cannot be detected"),
        ("unchunked", "not chunked: no chunk checksums"),
        ("crc", None),
    ],
)
def test_inspect_counts_every_message_and_says_how_the_file_was_written(tmp_path, variant, note):
    from pipeline.inspect_bags import format_inspection, inspect

    bag = rewrite(original(tmp_path), tmp_path / variant, **VARIANTS[variant])
    info = inspect([bag])
    assert info["topics"]["/c"]["count"] == info["topics"]["/r"]["count"] == len(ORDER)
    assert info["topics"]["/c"]["duplicates"] == len(ORDER) - len(set(ORDER))
    (m,) = info["mcap_storage"].values()
    line = next(x for x in format_inspection(info).splitlines() if x.startswith("MCAP "))
    if note is None:
        assert m["without_crc"] == 0 and m["message_index"] and ";" not in line
    else:
        assert note in line


def test_flight_recorded_without_message_index_gives_the_same_product(small_flight, tmp_path):
    """The small flight rewritten as rosbag2 writes it with ``noMessageIndex: true`` and zstd
    chunks: through the DAG, every dataset of both products equals the original's."""
    from conftest import run_dag
    from mutate import Flight, load_records, write_records

    from pipeline.io.h5 import read_h5

    sim, out = small_flight
    fl = Flight(sim)
    mcap_bag = write_records(load_records([sim / b for b in fl.config["bags"]]), tmp_path / "mcap", "ros2-mcap")[0]
    bag = rewrite(
        mcap_bag, tmp_path / "nomsgindex", compression=CT.ZSTD, index_types=NO_MESSAGE_INDEX, chunk_size=4 * 2**20
    )
    (f,) = bag.glob("*.mcap")
    assert not bags.mcap_storage(f)["message_index"]
    run_dag(fl.variant(tmp_path / "cfg", tmp_path / "out", bags=[bag]))
    for name in ("baseline.h5", "trajectories.h5"):
        a, b = read_h5(out / name), read_h5(tmp_path / "out" / name)
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{name}:{k}")
