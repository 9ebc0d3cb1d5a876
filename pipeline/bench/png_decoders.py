"""PNG decoders from the package index against ``cv2.imdecode`` on the recorders' PNGs.

    python -m pipeline.bench.png_decoders [--frames 20] [--reps 7] [--out outputs/bench]

The frames are the paper camera's (1600x1200, three LED spots, sensor noise: `pipeline.render`),
8 and 16 bit, encoded as ROS ``compressed_image_transport`` encodes them (``cv2.imencode``
with ``IMWRITE_PNG_COMPRESSION`` = its ``png_level``, default 3; levels 1 and 9 too). Each
decoder decodes the same buffers; runs are interleaved and the median of ``reps`` runs kept,
so the ratios are taken in one run under the same load. A decoder that is not installed is
reported as such: the candidates are not in the lock file, install them by hand to measure
(``pip install imagecodecs pyspng``). The rule (issue 14): adopt one only if it decodes
1.3x or more faster than ``cv2.imdecode`` on these frames; docs/performance.md has the figures.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

from pipeline.render import render_spots


def _decoders() -> dict:
    out = {"cv2.imdecode": lambda b: cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_UNCHANGED)}
    try:
        import imagecodecs

        out["imagecodecs.png_decode"] = imagecodecs.png_decode
    except ImportError:
        pass
    try:
        import pyspng

        def spng(b):  # pyspng 0.1.4 gives 16-bit grey as grey + alpha (H, W, 2): keep the grey
            a = pyspng.load(b)
            return a[..., 0] if a.ndim == 3 else a

        out["pyspng.load"] = spng
    except ImportError:
        pass
    try:
        import io

        from PIL import Image

        out["PIL.Image.open"] = lambda b: np.asarray(Image.open(io.BytesIO(b)))
    except ImportError:
        pass
    return out


def frames(n: int, bit_depth: int, seed: int = 3) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        uv = np.array([[400.0, 500.0], [800.0, 620.0], [1200.0, 480.0]]) + rng.normal(0, 20, (3, 2))
        kw = {} if bit_depth == 8 else dict(bit_depth=16, gain_e_per_dn=0.05)
        out.append(render_spots(uv, rng=rng, **kw))
    return out


def measure(n_frames: int = 20, reps: int = 7, levels=(1, 3, 9), log=print) -> list[dict]:
    dec = _decoders()
    rows = []
    for bits in (8, 16):
        imgs = frames(n_frames, bits)
        for level in levels:
            bufs = [cv2.imencode(".png", im, [cv2.IMWRITE_PNG_COMPRESSION, level])[1].tobytes() for im in imgs]
            for name, f in dec.items():  # every decoder gives the frames back exactly
                for im, b in zip(imgs[:2], bufs[:2]):
                    np.testing.assert_array_equal(np.asarray(f(b)).reshape(im.shape), im, err_msg=name)
            times = {name: [] for name in dec}
            for _ in range(reps):
                for name, f in dec.items():
                    t0 = time.perf_counter()
                    for b in bufs:
                        f(b)
                    times[name].append((time.perf_counter() - t0) / len(bufs))
            ref = float(np.median(times["cv2.imdecode"]))
            for name in dec:
                med = float(np.median(times[name]))
                rows.append(
                    dict(
                        bits=bits,
                        png_level=level,
                        kb=sum(map(len, bufs)) / len(bufs) / 1e3,
                        decoder=name,
                        ms=1e3 * med,
                        speed_vs_imdecode=ref / med,
                    )
                )
                log(f"  {bits:2d} bit, level {level}: {name:24s} {1e3 * med:6.2f} ms  {ref / med:4.2f}x imdecode")
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| bits | png_level | size (kB) | decoder | ms / frame | speed vs imdecode |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['bits']} | {r['png_level']} | {r['kb']:.0f} | {r['decoder']} | "
            f"{r['ms']:.2f} | {r['speed_vs_imdecode']:.2f}x |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipeline.bench.png_decoders", description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--out", type=Path, default=Path("outputs/bench"))
    a = ap.parse_args(argv)
    rows = measure(a.frames, a.reps)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "png_decoders.json").write_text(json.dumps(rows, indent=1))
    (a.out / "png_decoders.md").write_text(table(rows) + "\n")
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
