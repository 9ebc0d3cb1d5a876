"""The PNG decoder study (pipeline.bench.png_decoders) runs and checks what it compares."""

from pipeline.bench import png_decoders


def test_png_decoder_study_runs_on_exact_round_trips():
    rows = png_decoders.measure(n_frames=2, reps=1, levels=(3,), log=lambda *_: None)
    ref = [r for r in rows if r["decoder"] == "cv2.imdecode"]
    assert [r["bits"] for r in ref] == [8, 16]
    assert all(r["speed_vs_imdecode"] == 1.0 and r["ms"] > 0 for r in ref)
    # the recorder's frames are nearly incompressible: sensor noise (why no decoder wins)
    assert 0.5 * 1.92e3 < ref[0]["kb"] < 1.92e3
    assert "| 8 | 3 |" in png_decoders.table(rows)
