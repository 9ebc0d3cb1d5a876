"""Tests for pipeline.io.bags (ICD sections 3 and 4): write -> read round trips."""

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.io import bags
from pipeline.io.bags import iter_images, list_topics, read_ranges
from pipeline.io.mcap import mcap_parts
from pipeline.sim.bagwriter import BagWriter

T0 = 1_700_000_000 * 10**9 + 123_456_789  # a stamp with non-zero nanoseconds
DT = 50_000_000  # 20 Hz
H, W = 48, 64


def bag_path(tmp_path, kind, name="rec"):
    return tmp_path / (f"{name}.bag" if kind == "ros1" else f"{name}_{kind}")


def frame(k, dtype=np.uint8):
    rng = np.random.default_rng(k)
    hi = 255 if dtype == np.uint8 else 65535
    return rng.integers(0, hi + 1, (H, W)).astype(dtype)


@pytest.mark.parametrize("kind", bags.BAG_KINDS)
@pytest.mark.parametrize(
    "encoding, dtype, bigendian, padding",
    [
        ("mono8", np.uint8, False, 0),
        ("mono8", np.uint8, False, 5),
        ("mono16", np.uint16, False, 0),
        ("mono16", np.uint16, True, 0),
        ("mono16", np.uint16, True, 6),
        ("png", np.uint8, False, 0),
        ("png", np.uint16, False, 0),
    ],
)
def test_image_round_trip(tmp_path, kind, encoding, dtype, bigendian, padding):
    p = bag_path(tmp_path, kind)
    with BagWriter(p, kind) as w:
        for k in range(4):
            w.add_image(
                "/cam1/image_raw",
                T0 + k * DT,
                frame(k, dtype),
                encoding=encoding,
                step_padding=padding,
                bigendian=bigendian,
            )
    got = list(iter_images(w.paths, "/cam1/image_raw"))
    assert [s for s, _ in got] == [T0 + k * DT for k in range(4)]
    for k, (s, img) in enumerate(got):
        assert type(s) is int
        assert img.shape == (H, W) and img.dtype == dtype
        assert img.dtype.isnative
        np.testing.assert_array_equal(img, frame(k, dtype))


@pytest.mark.parametrize("kind", bags.BAG_KINDS)
def test_out_of_order_duplicates_split_parts(tmp_path, kind):
    # Storage (receive) order differs from stamp order; stamps 2 and 5 repeat; 3 parts.
    stamp_order = [0, 2, 1, 2, 4, 3, 5, 6, 5, 8, 7, 9]
    p = bag_path(tmp_path, kind)
    with BagWriter(p, kind) as w:
        for j, k in enumerate(stamp_order):
            if j in (4, 8):
                w.new_part()
            w.add_image("/c", T0 + k * DT, frame(k), receive_ns=T0 + j * DT + 10**6)
            w.add_range("/r", T0 + k * DT, 1.0 + k, 0.1, 100.0, receive_ns=T0 + j * DT)
    assert len(w.paths) == 3 and all(x.exists() for x in w.paths)
    topics = list_topics(w.paths)
    assert topics["/c"] == ("sensor_msgs/msg/Image", 12)
    assert topics["/r"] == ("sensor_msgs/msg/Range", 12)

    stats = {}
    got = list(iter_images(w.paths, "/c", stats=stats))
    assert [s for s, _ in got] == [T0 + k * DT for k in range(10)]
    for s, img in got:
        np.testing.assert_array_equal(img, frame((s - T0) // DT))
    assert stats["duplicates"] == 2
    assert stats["out_of_order"] == 4  # 1 after 2, 3 after 4, 5 after 6, 7 after 8
    assert stats["kept"] == 10 and stats["messages"] == 12

    rstats = {}
    r = read_ranges(w.paths, "/r", stats=rstats)
    np.testing.assert_array_equal(r.stamp_ns, T0 + np.arange(10) * DT)
    assert r.stamp_ns.dtype == np.int64
    np.testing.assert_array_equal(r.range_m, 1.0 + np.arange(10))
    assert r.valid.all()
    assert rstats["duplicates"] == 2 and rstats["out_of_order"] == 4

    # Only the first part: a subset, still sorted.
    sub = [s for s, _ in iter_images(w.paths[:1], "/c")]
    assert sub == sorted(set(T0 + k * DT for k in stamp_order[:4]))


@pytest.mark.parametrize("kind", ["ros1", "ros2-mcap"])
def test_start_stop_select_by_stamp_not_receive_time(tmp_path, kind):
    p = bag_path(tmp_path, kind)
    late = 500_000_000  # receive time 0.5 s after the stamp
    with BagWriter(p, kind) as w:
        for k in range(40):
            w.add_image("/c", T0 + k * DT, frame(k), receive_ns=T0 + k * DT + late)
    start, stop = T0 + 10 * DT, T0 + 20 * DT
    stats = {}
    got = [s for s, _ in iter_images(w.paths, "/c", start_ns=start, stop_ns=stop, stats=stats)]
    assert got == [T0 + k * DT for k in range(10, 20)]  # [start, stop) on header stamps
    assert stats["kept"] == 10
    # Selecting by receive time would have given stamps 0..9 here (received 0.5 s late):
    # a window ending 1 frame after T0 still finds the frame stamped T0.
    got = [s for s, _ in iter_images(w.paths, "/c", start_ns=T0 - 10 * DT, stop_ns=T0 + DT)]
    assert got == [T0]


def test_range_validity(tmp_path):
    p = bag_path(tmp_path, "ros2-sqlite3")
    with BagWriter(p, "ros2-sqlite3") as w:
        for k, r in enumerate([1.0, np.nan, np.inf, 0.05, 200.0, 0.1, 100.0]):
            w.add_range("/r", T0 + k * DT, r, 0.1, 100.0)
    rs = read_ranges(w.paths, "/r")
    np.testing.assert_array_equal(rs.valid, [True, False, False, False, False, True, True])
    assert len(rs) == 7
    np.testing.assert_allclose(rs.min_range, np.float32(0.1))
    assert rs.range_m[0] == 1.0


@pytest.mark.parametrize("kind", ["ros1", "ros2-sqlite3"])
@pytest.mark.parametrize("encoding", ["rgb8", "bayer_rggb8", "16UC1"])
def test_wrong_encoding(tmp_path, kind, encoding):
    p = bag_path(tmp_path, kind)
    with BagWriter(p, kind) as w:
        w.add_image("/c", T0, frame(0), encoding=encoding)
    with pytest.raises(InputError) as ei:
        list(iter_images(w.paths, "/c"))
    e = ei.value
    assert e.value == encoding
    assert "/c" in e.field and str(T0) in e.field
    assert str(w.paths[0]) in e.file


def test_jpeg_rejected(tmp_path):
    import cv2

    p = bag_path(tmp_path, "ros2-mcap")
    with BagWriter(p, "ros2-mcap") as w:
        ts = w._ts
        msg = ts.types[bags.COMPRESSED_IMAGE_TYPE](
            header=w._header(T0),
            format="jpeg",
            data=np.frombuffer(cv2.imencode(".jpg", frame(0))[1].tobytes(), np.uint8),
        )
        w._write("/c", bags.COMPRESSED_IMAGE_TYPE, msg, T0, None)
    with pytest.raises(InputError, match="png") as ei:
        list(iter_images(w.paths, "/c"))
    assert ei.value.value == "jpeg"


def test_missing_topic_and_wrong_type(tmp_path):
    p = bag_path(tmp_path, "ros1")
    with BagWriter(p, "ros1") as w:
        w.add_image("/cam1/image_raw", T0, frame(0))
        w.add_range("/lrf1/range", T0, 1.0, 0.1, 10.0)
    with pytest.raises(InputError) as ei:
        list(iter_images(w.paths, "/cam2/image_raw"))
    assert "/cam1/image_raw" in ei.value.problem and "/lrf1/range" in ei.value.problem
    with pytest.raises(InputError) as ei:
        read_ranges(w.paths, "/nope")
    assert "/lrf1/range" in ei.value.problem
    with pytest.raises(InputError, match="wrong message type"):
        list(iter_images(w.paths, "/lrf1/range"))
    with pytest.raises(InputError, match="wrong message type"):
        read_ranges(w.paths, "/cam1/image_raw")
    with pytest.raises(InputError, match="does not exist"):
        list_topics([tmp_path / "none.bag"])


def test_stamp_exact_integer_arithmetic(tmp_path):
    # A stamp whose float64 ns value would round: sec * 1e9 + nsec must stay exact.
    s = 1_799_999_999 * 10**9 + 999_999_999
    assert float(s) != s
    p = bag_path(tmp_path, "ros2-sqlite3")
    with BagWriter(p, "ros2-sqlite3") as w:
        w.add_image("/c", s, frame(0))
        w.add_range("/r", s, 1.0, 0.1, 10.0)
    assert [t for t, _ in iter_images(w.paths, "/c")] == [s]
    assert int(read_ranges(w.paths, "/r").stamp_ns[0]) == s


@pytest.mark.parametrize("kind", ["ros1", "ros2-mcap"])
def test_single_pass_equals_two_pass_and_overflow(tmp_path, kind):
    # Image of stamp 0 stored 6 messages late, plus duplicates; both paths give the same
    # images and stats while the reorder buffer holds it, and a buffer too small raises
    # ReorderOverflow (the caller then reads again with reorder_buffer=None).
    stamp_order = [1, 2, 3, 4, 3, 5, 6, 0, 7, 9, 8, 9]
    p = bag_path(tmp_path, kind)
    with BagWriter(p, kind) as w:
        for j, k in enumerate(stamp_order):
            w.add_image("/c", T0 + k * DT, frame(k), receive_ns=T0 + j * DT)
    ref_stats, one_stats = {}, {}
    ref = list(iter_images(w.paths, "/c", stats=ref_stats, reorder_buffer=None))
    one = list(iter_images(w.paths, "/c", stats=one_stats, reorder_buffer=7))
    assert [s for s, _ in ref] == [T0 + k * DT for k in range(10)]
    assert [s for s, _ in one] == [s for s, _ in ref]
    for (_, a), (_, b) in zip(ref, one):
        np.testing.assert_array_equal(a, b)
    assert one_stats == ref_stats
    assert ref_stats["duplicates"] == 2 and ref_stats["kept"] == 10
    # a window: messages outside it are counted the same way
    w_ref, w_one = {}, {}
    a = [s for s, _ in iter_images(w.paths, "/c", T0 + 2 * DT, T0 + 8 * DT, w_ref, None)]
    b = [s for s, _ in iter_images(w.paths, "/c", T0 + 2 * DT, T0 + 8 * DT, w_one, 2)]
    assert a == b == [T0 + k * DT for k in range(2, 8)] and w_ref == w_one
    with pytest.raises(bags.ReorderOverflow, match="reorder buffer"):
        list(iter_images(w.paths, "/c", reorder_buffer=6))


def test_measure_chunk_falls_back_to_two_passes(tmp_path, monkeypatch):
    # The stage restarts in two passes on ReorderOverflow and logs it.
    from types import SimpleNamespace

    from pipeline.workflow.steps import measure_frames as stages

    calls = []

    def fake_iter(paths, topic, start_ns, stop_ns, stats=None, reorder_buffer=32):
        calls.append(reorder_buffer)
        if reorder_buffer is not None:
            yield T0, np.zeros((2, 2), np.uint8)
            raise bags.ReorderOverflow("bag", "topic /c message 9", T0 - 1, "late")
        stats.update(kept=0)
        return

    monkeypatch.setattr(stages, "iter_images", fake_iter)

    class Cam:
        width = height = 2

    class Cal:
        camera = Cam()
        camera_time_offset_s = 0.0

    class Plan:
        class flight:
            calibration, bags, gps_week, leap_seconds = "c", ["b"], 2300, 18
            topics = {"ant1": type("T", (), {"image": "/c"})}
            processing = type("P", (), {"track_reset_s": 1.0, "range_max_gap_s": 0.1})

        chunks = [(T0, T0 + 10 * DT)]
        read_bags = ["b"]
        calibration = {"ant1": Cal()}

    monkeypatch.setattr(stages, "read_h5", lambda _: {})
    monkeypatch.setattr(stages, "load_nominal", lambda _: None)
    written = {}
    monkeypatch.setattr(stages, "write_h5", lambda path, ds, attrs: written.update(ds=ds, attrs=attrs))
    stages.run(
        Plan,
        SimpleNamespace(ranges="r", nominal="n"),
        SimpleNamespace(frames=tmp_path / "out.h5"),
        SimpleNamespace(side="ant1", chunk="0"),
    )
    assert calls == [bags.REORDER_BUFFER, None]
    assert written["ds"]["/stamp_ns"][0].size == 0  # the first pass's frame was discarded


#: stamps in storage order: out of order and repeated (as recorders may store them)
DISORDER = [0, 2, 1, 2, 4, 3, 5, 6, 5, 8, 7, 9]


def _disordered_two_parts(p, kind):
    """Images on /c and ranges on /r stored in DISORDER, split in two parts; the writer."""
    with BagWriter(p, kind) as w:
        for j, k in enumerate(DISORDER):
            if j == 6:
                w.new_part()
            w.add_image("/c", T0 + k * DT, frame(k), receive_ns=T0 + j * DT + 10**6)
            w.add_range("/r", T0 + k * DT, 1.0 + k, 0.1, 100.0, receive_ns=T0 + j * DT)
    return w


@pytest.mark.parametrize("compressed", [False, True])
def test_zero_copy_mcap_messages_equal_rosbags(tmp_path, monkeypatch, compressed):
    """The memory-mapped MCAP source yields what rosbags' own reader yields, message for
    message and in the same order (out of order storage, duplicates, two topics, split parts,
    a receive-time window); compressed chunks go through rosbags."""
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, Writer as Writer2

    if compressed:
        real_open = Writer2.open

        def open_compressed(self):
            self.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
            return real_open(self)

        monkeypatch.setattr(Writer2, "open", open_compressed)
    w = _disordered_two_parts(bag_path(tmp_path, "ros2-mcap"), "ros2-mcap")
    with bags.open_bags(w.paths) as reader:
        assert mcap_parts(reader) is not None
        chunks = [c for _, files in mcap_parts(reader) for st in files for c in st.chunks]
        assert {c.compression for c in chunks} == ({"zstd"} if compressed else {""})
        for topics, lo, hi in ((("/c", "/r"), None, None), (("/c",), T0 + 3 * DT, T0 + 8 * DT)):
            conns = [c for c in reader.connections if c.topic in topics]
            ours = [(c.topic, t, bytes(raw)) for c, t, raw in bags.read_messages(reader, conns, lo, hi)]
            ref = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages(connections=conns, start=lo, stop=hi)]
            assert ours == ref and len(ours) > 0
    # images from the zero-copy path are views of the file, equal to what was written
    got = list(iter_images(w.paths, "/c"))
    for s, img in got:
        np.testing.assert_array_equal(img, frame((s - T0) // DT))


def _with_chunk_crcs(path):
    """Write the CRC-32 of every uncompressed chunk into an MCAP file (rosbags' writer leaves
    0, 'none'; ros2 bag record writes them); returns the chunk byte ranges."""
    import zlib

    from rosbags.rosbag2.storage_mcap import McapReader

    st = McapReader(path)
    st.open()
    ranges = [(c.chunk_start_offset, c.chunk_start_offset + 49, c.uncompressed_size) for c in st.chunks]
    st.close()
    data = bytearray(path.read_bytes())
    for c0, a, n in ranges:
        data[c0 + 33 : c0 + 37] = (zlib.crc32(data[a : a + n])).to_bytes(4, "little")
    path.write_bytes(bytes(data))
    return ranges


def test_chunk_crc_check_passes_then_names_a_damaged_chunk(tmp_path):
    p = bag_path(tmp_path, "ros2-mcap")
    with BagWriter(p, "ros2-mcap") as w:
        for k in range(6):
            w.add_image("/c", T0 + k * DT, frame(k))
    f = next(p.glob("*.mcap"))
    ranges = _with_chunk_crcs(f)
    data = f.read_bytes()

    def feed(buf, step):
        chk = bags.ChunkCrcCheck(f)
        for a in range(0, len(buf), step):
            chk.update(a, buf[a : a + step])
        return chk

    assert feed(data, 1000).checked == len(ranges) == len(feed(data, 7).chunks) > 0
    bad = bytearray(data)
    c0, a, n = ranges[0]
    bad[a + n - 100] ^= 0x01  # one bit of a pixel of the last image in the chunk
    with pytest.raises(InputError, match=f"MCAP chunk at byte {c0}.*checksum mismatch"):
        feed(bytes(bad), 4096)
    # the images themselves still read (the zero-copy reader does not check CRCs)
    f.write_bytes(bytes(bad))
    assert len(list(iter_images(w.paths, "/c"))) == 6


def test_image_stamp_span_from_the_ends_of_an_mcap(tmp_path):
    """The stamp span comes from the first and last seconds only and covers every stamp (images
    received up to 1.5 s after their stamp, stored out of order); sqlite3 gives None."""
    for kind in ("ros2-mcap", "ros1", "ros2-sqlite3"):
        p = bag_path(tmp_path, kind)
        order = [1, 0, 2, 4, 3] + list(range(5, 200)) + [201, 200]
        with BagWriter(p, kind) as w:
            for j, k in enumerate(order):
                w.add_image("/c", T0 + k * DT, frame(k % 7), receive_ns=T0 + j * DT + 1_500_000_000)
                w.add_range("/r", T0 + k * DT, 1.0, 0.1, 100.0, receive_ns=T0 + j * DT)
        with bags.open_bags(w.paths) as r:
            span = (int(r.start_time), int(r.end_time))
        got = bags.image_stamp_span_ns(w.paths, ["/c"], span)
        assert got == ((T0, T0 + 201 * DT) if kind != "ros2-sqlite3" else None)


@pytest.mark.parametrize("compression", ["none", "bz2", "lz4"])
def test_ros1_messages_equal_rosbags(tmp_path, monkeypatch, compression):
    """The ROS 1 index-driven source (uncompressed chunks zero-copy) yields what rosbags' own
    reader yields, message for message and in the same order: out of order storage,
    duplicates, two topics, split parts, small chunks, a receive-time window."""
    from rosbags.rosbag1 import Writer as Writer1

    real_open = Writer1.open

    def open_small_chunks(self):
        if compression != "none":
            self.set_compression(getattr(Writer1.CompressionFormat, compression.upper()))
        self.chunk_threshold = 5000  # a few messages per chunk
        return real_open(self)

    monkeypatch.setattr(Writer1, "open", open_small_chunks)
    w = _disordered_two_parts(tmp_path / "rec.bag", "ros1")
    monkeypatch.undo()  # the copies below are written by the plain writer
    stamp_order = DISORDER
    assert len(w.paths) == 2
    with bags.open_bags(w.paths) as reader:
        from rosbags.rosbag1.reader import decompressors

        assert {c.decompressor for rd in reader.readers for c in rd.chunks.values()} == {decompressors[compression]}
        assert sum(len(rd.chunks) for rd in reader.readers) > 4
        for topics, lo, hi in ((("/c", "/r"), None, None), (("/r",), None, None), (("/c",), T0 + 3 * DT, T0 + 8 * DT)):
            conns = [c for c in reader.connections if c.topic in topics]
            ours = [(c.topic, t, bytes(raw)) for c, t, raw in bags.read_messages(reader, conns, lo, hi)]
            ref = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages(connections=conns, start=lo, stop=hi)]
            assert ours == ref and len(ours) > 0
    got = list(iter_images(w.paths, "/c"))
    assert [s for s, _ in got] == [T0 + k * DT for k in sorted(set(stamp_order))]
    for s, img in got:
        np.testing.assert_array_equal(img, frame((s - T0) // DT))
    # the uncompressed copies (decompress once per run) read as the original, part for part
    assert bags.compressed_ros1_parts(w.paths) == ([] if compression == "none" else [0, 1])
    copies = [tmp_path / f"copy{k}.bag" for k in range(2)]
    for p, c in zip(w.paths, copies):
        bags.unpack_ros1(p, c)
    assert bags.compressed_ros1_parts(copies) == []
    with bags.open_bags(w.paths) as ref_reader, bags.open_bags(copies) as copy_reader:
        for topics in (("/c", "/r"), ("/r",)):
            ref = [
                (c.topic, t, bytes(raw))
                for c, t, raw in ref_reader.messages(
                    connections=[c for c in ref_reader.connections if c.topic in topics]
                )
            ]
            got = [
                (c.topic, t, bytes(raw))
                for c, t, raw in bags.read_messages(
                    copy_reader, [c for c in copy_reader.connections if c.topic in topics]
                )
            ]
            assert got == ref
