"""Which of Snakemake's lock files a killed run left (pipeline.workflow.locks)."""

from __future__ import annotations

from pipeline.workflow.locks import stale_locks


def test_only_the_lock_files_naming_the_output_dir_are_stale(tmp_path):
    work = tmp_path / "repo"
    locks = work / ".snakemake" / "locks"
    locks.mkdir(parents=True)
    a, b = tmp_path / "out-a", tmp_path / "out-ab"  # out-ab shares out-a's prefix, not its folder
    (locks / "0.input.lock").write_text(f"{tmp_path}/sim/bag.mcap\n{a}/work/ant1/frames.h5\n")
    (locks / "0.output.lock").write_text(f"{a}/baseline.h5\n")
    (locks / "1.input.lock").write_text(f"{tmp_path}/sim/bag.mcap\n{b}/work/ant1/frames.h5\n")
    (locks / "1.output.lock").write_text(f"{b}/baseline.h5\n")
    (locks / "2.output.lock").write_text("../out-a/trajectories.h5\n")  # relative to the working dir
    (locks / "2.input.lock").write_text("config/demo.yaml\n")  # inputs only outside any output_dir
    got = [p.name for p in stale_locks(work, a)]
    assert got == ["0.input.lock", "0.output.lock", "2.output.lock"]
    assert [p.name for p in stale_locks(work, b)] == ["1.input.lock", "1.output.lock"]
    assert stale_locks(tmp_path / "nowhere", a) == []
