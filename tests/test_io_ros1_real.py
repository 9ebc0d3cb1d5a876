"""ROS 1 bags as the real ROS 1 library writes them (Debian's python3-rosbag, ROS 1.15).

A bag written by rosbags is rewritten by ``rosbag.Bag`` (the library ``rosbag record`` and
``rosbag compress`` are built on: its own header field order, connection records inside the
chunks, bz2 and lz4 chunks) and read back through the pipeline's readers: every message must be
the original's, in rosbags' order. The real library runs under the system Python
(``/usr/bin/python3``), not the project's venv; `.ci/run` installs it (``apt-get install
python3-rosbag``). Outside CI the tests skip where it is missing.
"""

from __future__ import annotations

import os
import subprocess
import textwrap
from pathlib import Path

import numpy as np
import pytest

from pipeline.io import bags
from pipeline.io.bags import iter_images, read_ranges
from pipeline.sim.bagwriter import BagWriter

SYSTEM_PY = "/usr/bin/python3"
T0 = 1_700_000_000_000_000_000
DT = 10_000_000
ORDER = [0, 2, 1, 2, 4, 3, 5, 6, 5, 8, 7, 9, 10, 11]


def _have_rosbag() -> bool:
    if not Path(SYSTEM_PY).exists():
        return False
    return subprocess.run([SYSTEM_PY, "-c", "import rosbag, roslz4"], capture_output=True).returncode == 0


if not _have_rosbag():
    if os.environ.get("CI"):
        raise RuntimeError("CI: python3-rosbag is missing (.ci/run installs it with apt-get)")
    pytest.skip("the real ROS 1 library (apt-get install python3-rosbag) is not installed", allow_module_level=True)

REWRITE = textwrap.dedent("""
    import sys, rosbag
    src, dst, compression, threshold = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
    with rosbag.Bag(src) as inbag, rosbag.Bag(dst, "w", compression=compression,
                                              chunk_threshold=threshold) as outbag:
        for topic, msg, t, hdr in inbag.read_messages(raw=True, return_connection_header=True):
            outbag.write(topic, msg, t, raw=True, connection_header=hdr)
""")


def frame(k):
    img = np.zeros((48, 64), np.uint8)
    img[k % 48, :] = 200
    img[:, (3 * k) % 64] = 100
    return img


@pytest.fixture(scope="module")
def original(tmp_path_factory):
    p = tmp_path_factory.mktemp("ros1") / "orig.bag"
    with BagWriter(p, "ros1") as w:
        for j, k in enumerate(ORDER):
            w.add_image("/c", T0 + k * DT, frame(k), receive_ns=T0 + j * DT + 10**6)
            w.add_range("/r", T0 + k * DT, 1.0 + k, 0.1, 100.0, receive_ns=T0 + j * DT + 2 * 10**6)
    return w.paths[0]


def _messages(paths, topics, lo=None, hi=None, ours=True):
    with bags.open_bags(paths) as reader:
        conns = [c for c in reader.connections if c.topic in topics]
        src = (
            bags.read_messages(reader, conns, lo, hi) if ours else reader.messages(connections=conns, start=lo, stop=hi)
        )
        return [(c.topic, t, bytes(raw)) for c, t, raw in src]


@pytest.mark.parametrize(
    "compression,threshold", [("none", 768 * 1024), ("none", 4096), ("bz2", 4096), ("lz4", 4096), ("bz2", 768 * 1024)]
)
def test_bags_of_the_real_ros1_library_read_as_the_original(original, tmp_path, compression, threshold):
    dst = tmp_path / f"{compression}.bag"
    subprocess.run(
        [SYSTEM_PY, "-c", REWRITE, str(original), str(dst), compression, str(threshold)],
        check=True,
        capture_output=True,
    )
    ref = _messages([original], ("/c", "/r"), ours=False)
    assert len(ref) == 2 * len(ORDER)
    assert _messages([dst], ("/c", "/r")) == ref
    assert _messages([dst], ("/c", "/r"), ours=False) == ref  # rosbags agrees on the rewrite
    lo, hi = T0 + 3 * DT + 10**6, T0 + 8 * DT + 10**6
    assert _messages([dst], ("/c",), lo, hi) == [m for m in ref if m[0] == "/c" and lo <= m[1] < hi]
    got = list(iter_images([dst], "/c"))
    assert [s for s, _ in got] == [T0 + k * DT for k in sorted(set(ORDER))]
    for s, img in got:
        np.testing.assert_array_equal(img, frame((s - T0) // DT))
    r = read_ranges([dst], "/r")
    np.testing.assert_array_equal(r.range_m, [1.0 + k for k in sorted(set(ORDER))])


def test_flight_compressed_by_the_real_ros1_library_gives_the_same_product(small_flight, tmp_path):
    """The small flight as ``rosbag compress`` writes it by default (bz2; lz4 chunks are read
    the same way, see above), split in two parts: each part is hashed and decompressed once
    (``unpack_bag``), every reading job reads the uncompressed copies (deleted after the run),
    and both products equal the original's dataset for dataset; the provenance names the
    original parts."""
    compression = "bz2"
    import json

    import h5py

    from conftest import run_dag
    from mutate import Flight, load_records, write_records

    from pipeline.io.h5 import read_h5

    sim, out = small_flight
    fl = Flight(sim)
    recs = load_records([sim / b for b in fl.config["bags"]])
    half = len(recs) // 2
    parts = []
    for k, rr in enumerate((recs[:half], recs[half:])):
        plain = write_records(rr, tmp_path / f"plain{k}.bag", "ros1")[0]
        dst = tmp_path / f"part{k}.bag"
        subprocess.run(
            [SYSTEM_PY, "-c", REWRITE, str(plain), str(dst), compression, str(768 * 1024)],
            check=True,
            capture_output=True,
        )
        plain.unlink()
        parts.append(dst)
    assert bags.compressed_ros1_parts(parts) == [0, 1]
    o = tmp_path / "out"
    run_dag(fl.variant(tmp_path / "cfg", o, bags=parts))
    for name in ("baseline.h5", "trajectories.h5"):
        a, b = read_h5(out / name), read_h5(o / name)
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=f"{name}:{key}")
    for k in (0, 1):
        text = (o / "logs" / f"unpack_bag_{k}.log").read_text()
        assert "chunks decompressed once" in text
    assert not list((o / "work" / "unpacked").glob("*.bag"))  # temporary: removed after use
    with h5py.File(o / "baseline.h5", "r") as f:
        sha = json.loads(f.attrs["provenance"])["sha256"]
    assert {"part0.bag", "part1.bag"} <= {Path(p).name for p in sha}
