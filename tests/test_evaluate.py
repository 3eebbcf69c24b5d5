"""The evaluation's bookkeeping on a tiny input at 64³: every method gets a row, a
failing peer is recorded as failed (not a crash), the sheet is a real picture, and the
summary numbers are the rows' means."""

import numpy as np

from triflow import evaluate
from triflow.examples import beveled_cube
from triflow.extraction.meshfile import write_mesh
from triflow.model.generate import load_models


def test_rows_failures_sheet_and_summary(tmp_path, monkeypatch):
    V, F = beveled_cube()
    src = tmp_path / "cage.ply"
    write_mesh(str(src), V, F)

    def broken(V, F, faces):
        raise RuntimeError("this peer always fails")
    monkeypatch.setitem(evaluate.PEERS, "broken-peer", broken)
    rows = evaluate.evaluate_file(str(src), load_models(device="cpu"), densify_res=64, resolution=64,
                                  steps=3, sheet_dir=str(tmp_path / "sheets"))
    methods = [r["method"] for r in rows]
    assert methods[0] == "triflow" and "meshoptimizer" in methods and "broken-peer" in methods
    bad = next(r for r in rows if r["method"] == "broken-peer")
    assert bad["failed"] == "RuntimeError: this peer always fails"
    ok = [r for r in rows if "failed" not in r]
    assert all(r["budget"] == 44 and 0.0 <= r["slivers"] <= 1.0 for r in ok)
    png = (tmp_path / "sheets" / "cage.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    summ = {s["method"]: s for s in evaluate.summarise(rows)}
    assert summ["broken-peer"]["failed"] == 1 and summ["broken-peer"]["inputs"] == 1
    mo = next(r for r in rows if r["method"] == "meshoptimizer")
    assert np.isclose(summ["meshoptimizer"]["face_error_mean"], mo["face_error"])
    assert "| broken-peer | 1 | 1 |" in evaluate.markdown(None, evaluate.summarise(rows), {}, "tiny")


def test_dense_inputs_and_resume(tmp_path):
    import csv
    from triflow.examples import sculpted
    V, F = sculpted(*beveled_cube(), subdivisions=2, seed=0)
    (tmp_path / "in").mkdir()
    write_mesh(str(tmp_path / "in" / "blob.ply"), V, F)
    args = [str(tmp_path / "in"), "--faces", "60", "--resolution", "64", "--steps", "2",
            "--out", str(tmp_path / "out"), "--no-sheets"]
    assert evaluate.main(args) == 0
    rows = list(csv.DictReader(open(tmp_path / "out" / "results.csv")))
    assert {r["budget"] for r in rows} == {"60"} and {r["input"] for r in rows} == {"blob"}
    n = len(rows)
    assert evaluate.main(args + ["--resume"]) == 0          # nothing left to do
    assert len(list(csv.DictReader(open(tmp_path / "out" / "results.csv")))) == n
    assert "every method asked for 60 triangles" in (tmp_path / "out" / "summary.md").read_text()
