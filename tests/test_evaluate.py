"""The evaluation's bookkeeping on tiny inputs at 64³: every method gets a row, a
failing peer is recorded as failed (not a crash), a missing peer is skipped with a note,
the per-output numbers match hand-computed values, the summary's means and medians are
the rows', the sheets and the grid are real pictures of the expected size, and memory
is really measured."""

import numpy as np
import pytest

from triflow.evaluation import evaluate
from triflow.examples import beveled_cube
from triflow.extraction.meshfile import write_mesh
from triflow.model.generate import load_models
from triflow.evaluation.render import read_png


def test_rows_failures_sheet_and_summary(tmp_path, monkeypatch):
    V, F = beveled_cube()
    src = tmp_path / "cage.ply"
    write_mesh(str(src), V, F)

    def broken(V, F, faces):
        raise RuntimeError("this peer always fails")
    monkeypatch.setitem(evaluate.PEERS, "broken-peer", (broken, "numpy"))
    rows = evaluate.evaluate_file(str(src), load_models("draft", "cpu"), densify_res=64, resolution=64,
                                  steps=3, sheet_dir=str(tmp_path / "sheets"))
    methods = [r["method"] for r in rows]
    assert methods[:5] == [*evaluate.REFERENCE_ROWS, "triflow", evaluate.MATCHED, evaluate.NO_FIELD]
    by = {r["method"]: r for r in rows}
    assert by["artist mesh"]["chamfer"] < 1e-9 and by["artist mesh"]["faces"] == 44
    assert by["dense input"]["faces"] > 1000 and evaluate.one_closed_part(V, F)
    assert by["triflow"]["faithful"] == (by["dense input"]["chamfer"] < evaluate.FAITHFUL_DENSE)
    assert {"meshoptimizer", "fast-simplification", "instant meshes", "acvd", "blender decimate",
            "blender quadriflow", "broken-peer"} <= set(methods)
    bad = next(r for r in rows if r["method"] == "broken-peer")
    assert bad["failed"] == "RuntimeError: this peer always fails"
    assert bad["seconds"] >= 0.0 and bad["peak_mib"] >= 0.0
    ok = [r for r in rows if "failed" not in r and r["method"] not in evaluate.REFERENCE_ROWS]
    assert all(r["budget"] == 44 and 0.0 <= r["slivers"] <= 1.0 and r["peak_mib"] >= 0.0 for r in ok)
    dec = next(r for r in rows if r["method"] == "blender decimate")
    assert abs(dec["faces"] - 44) <= 2 and dec["manifold"]
    img = read_png(str(tmp_path / "sheets" / "cage.png"))
    n = len(methods)                                              # artist mesh, dense input, the methods
    cols = evaluate.SHEET_COLUMNS
    assert img.shape == (-(-n // cols) * (256 + 30), cols * 256, 3)
    assert (img != 255).any(axis=2).mean() > 0.05                 # pictures, not a blank page
    summ = {s["method"]: s for s in evaluate.summarise(rows)}
    assert summ["broken-peer"]["failed"] == 1 and summ["broken-peer"]["inputs"] == 1
    mo = next(r for r in rows if r["method"] == "meshoptimizer")
    assert np.isclose(summ["meshoptimizer"]["face_error_mean"], mo["face_error"])
    md = evaluate.markdown(None, evaluate.summarise(rows), {}, "tiny")
    assert "| broken-peer | 1 | 1 |" in md and "## Definitions" in md and "*peak MiB*" in md
    # the grid: one header, one name strip and one half-size line per input
    evaluate.write_grid(str(tmp_path / "grid.png"), [("cage", str(tmp_path / "sheets" / "cage.png"))] * 2,
                        methods)
    grid = read_png(str(tmp_path / "grid.png"))
    assert grid.shape == (16 + 2 * (14 + 128), n * 128, 3)
    assert (grid[30:158] != 255).any(axis=2).mean() > 0.05


def test_per_output_numbers_by_hand():
    # a unit square of two right triangles, budget 4, compared with itself
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    F = np.array([[0, 1, 2], [0, 2, 3]])
    m = evaluate.mesh_metrics(V, F, V, F, budget=4)
    assert m["faces"] == 2 and m["face_error"] == -0.5
    assert m["quad_ratio"] == 1.0                    # the two triangles make one square quad
    assert m["slivers"] == 0.0                       # smallest angle 45°
    assert m["chamfer"] < 1e-9 and m["manifold"]
    # valences: vertices 0 and 2 have 3 edges (two sides and the diagonal), 1 and 3 have 2
    hist = np.array(m["valence_hist"].split(), int)
    assert hist[2] == 2 and hist[3] == 2 and hist.sum() == 4
    # the same square shifted 0.1 out of its plane: every point is 0.1 from the other
    m = evaluate.mesh_metrics(V + [0, 0, 0.1], F, V, F, budget=2)
    assert m["face_error"] == 0.0
    assert m["chamfer"] == pytest.approx(0.1, abs=1e-9) and m["hausdorff"] == pytest.approx(0.1, abs=1e-9)


def test_summary_means_medians_and_valences():
    rows = [{"method": "a", "manifold": True, "face_error": e, "chamfer": c, "hausdorff": 0.0,
             "quad_ratio": 0.5, "slivers": 0.0, "seconds": 1.0, "peak_mib": 2.0,
             "valence_hist": "0 0 0 0 2 0 2 0 0 0 0 0 1"}
            for e, c in [(-0.1, 1.0), (0.1, 2.0), (0.5, 6.0)]]
    rows.append({"method": "a", "failed": "no"})
    s = evaluate.summarise(rows)[0]
    assert s["inputs"] == 4 and s["failed"] == 1 and s["manifold"] == 3
    assert s["chamfer_mean"] == pytest.approx(3.0) and s["chamfer_median"] == pytest.approx(2.0)
    assert s["face_error_mean"] == pytest.approx(0.5 / 3) and s["face_error_mean_abs"] == pytest.approx(0.7 / 3)
    # pooled valences 4: 6, 6: 6, ≥8: 3 of 15 vertices
    assert s["valence"] == pytest.approx([0, 0, 0.4, 0, 0.4, 0, 0.2])
    assert "| a | 4 | 1 | 3 / 3 | 23.3% | +16.7% / +10.0% | 3.00000 / 2.00000 |" in evaluate.table([s])


def test_missing_peer_is_skipped_with_a_note(monkeypatch):
    monkeypatch.setitem(evaluate.PEERS, "phantom", (lambda V, F, k: (V, F), "no_such_module_here"))
    peers, notes = evaluate.available_peers()
    assert "phantom" not in peers and "meshoptimizer" in peers
    assert "phantom skipped: the module `no_such_module_here` is not installed here" in notes


def test_measured_sees_a_real_allocation():
    with evaluate.measured() as m:
        a = np.ones(25_000_000)                      # 191 MiB, touched
        a.sum()
    del a
    assert m.how in ("rss", "tracemalloc")
    assert 150.0 < m.peak_mib < 400.0 and m.seconds > 0.0
    with evaluate.measured() as m2:
        pass
    assert m2.peak_mib < 50.0


def test_dense_inputs_resume_and_earlier_peer_rows(tmp_path, monkeypatch):
    import csv
    from triflow.examples import sculpted
    V, F = sculpted(*beveled_cube(), subdivisions=2, seed=0)
    (tmp_path / "in").mkdir()
    write_mesh(str(tmp_path / "in" / "blob.ply"), V, F)
    args = [str(tmp_path / "in"), "--faces", "60", "--resolution", "64", "--steps", "2", "--weights", "draft",
            "--out", str(tmp_path / "out")]
    assert evaluate.main(args) == 0
    rows = list(csv.DictReader(open(tmp_path / "out" / "results.csv")))
    assert {r["budget"] for r in rows} == {"60"} and {r["input"] for r in rows} == {"blob"}
    n = len(rows)
    assert (tmp_path / "out" / "sheets" / "blob.png").exists() and (tmp_path / "out" / "summary.png").exists()
    assert evaluate.main(args + ["--resume"]) == 0          # nothing left to do
    assert len(list(csv.DictReader(open(tmp_path / "out" / "results.csv")))) == n
    summary = (tmp_path / "out" / "summary.md").read_text()
    assert "every method asked for 60 triangles" in summary and "| blender quadriflow |" in summary
    # the peers' rows of that run, taken instead of running the peers (here they would fail)
    for name, (_, package) in list(evaluate.PEERS.items()):
        monkeypatch.setitem(evaluate.PEERS, name, (lambda V, F, n: 1 / 0, package))
    again = [*args[:-1], str(tmp_path / "again"), "--peer-rows", str(tmp_path / "out" / "results.csv")]
    assert evaluate.main(again) == 0
    first = {r["method"]: r for r in evaluate.read_results(str(tmp_path / "out" / "results.csv"))}
    second = {r["method"]: r for r in evaluate.read_results(str(tmp_path / "again" / "results.csv"))}
    assert set(second) == set(first)
    for m in evaluate.PEERS:
        if m in first:
            assert "failed" not in second[m] and second[m]["chamfer"] == first[m]["chamfer"], m
    assert "peer rows from" in (tmp_path / "again" / "summary.md").read_text()
    with pytest.raises(SystemExit):
        evaluate.main([*args, "--peer-rows", str(tmp_path / "none.csv")])


def test_bad_arguments_are_refused(tmp_path, capsys):
    with pytest.raises(SystemExit):
        evaluate.main([str(tmp_path / "nothing.ply"), "--out", str(tmp_path / "o")])
    assert "no such file or folder" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        evaluate.main([str(tmp_path), "--faces", "0", "--out", str(tmp_path / "o")])
    assert "--faces must be at least 4, got 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        evaluate.main([str(tmp_path), "--peers", "meshoptimizer,nope", "--out", str(tmp_path / "o")])
    assert "unknown peer 'nope'; choose from fast-simplification" in capsys.readouterr().err


def test_peers_can_be_chosen(tmp_path):
    V, F = beveled_cube()
    src = tmp_path / "cage.ply"
    write_mesh(str(src), V, F)
    models = load_models("draft", "cpu")
    only = evaluate.evaluate_file(str(src), models, densify_res=64, resolution=64, steps=2,
                                  peers=["meshoptimizer"])
    assert [r["method"] for r in only] == [*evaluate.REFERENCE_ROWS, "triflow", evaluate.MATCHED, evaluate.NO_FIELD,
                                           "meshoptimizer"]
    none = evaluate.evaluate_file(str(src), models, densify_res=64, resolution=64, steps=2, peers=[],
                                  control=False)
    assert [r["method"] for r in none] == [*evaluate.REFERENCE_ROWS, "triflow", evaluate.MATCHED]
    assert none[3]["faces"] <= 44                                  # the budget is a cap
    # the control: the same proxy decimated without a field meets the budget, manifold
    ctl = next(r for r in only if r["method"] == evaluate.NO_FIELD)
    assert 40 <= ctl["faces"] <= 44 and ctl["manifold"] and ctl["chamfer"] < 0.01
    md = evaluate.markdown(None, evaluate.summarise(only), {}, "tiny")
    assert f"| {evaluate.NO_FIELD} | 1 | 0 |" in md and "the control" in md


def test_ceiling_rows_extract_the_artist_meshs_own_field(tmp_path, capsys):
    V, F = beveled_cube()
    src = tmp_path / "cage.ply"
    write_mesh(str(src), V, F)
    models = load_models("draft", "cpu")
    rows = evaluate.evaluate_file(str(src), models, densify_res=64, resolution=48, steps=2, peers=[],
                                  ceiling=True)
    assert [r["method"] for r in rows] == [*evaluate.REFERENCE_ROWS, "triflow", evaluate.MATCHED, evaluate.NO_FIELD,
                                           *evaluate.EXACT, *evaluate.exact_rows(48)]
    by = {r["method"]: r for r in rows}
    for exact, matched in (evaluate.EXACT, evaluate.exact_rows(48)):
        assert by[exact]["manifold"] and by[matched]["manifold"] and by[matched]["faces"] <= 44
        # at 64³ (the model grid) and at the 48³ extraction grid the cage's own field gives
        # back the cage: measured Chamfer 0.0003 (the network's budget row: 0.005)
        assert by[exact]["faces"] == 44 and by[exact]["chamfer"] < 0.002
    md = evaluate.markdown(None, evaluate.summarise(rows), {}, "tiny")
    assert "| exact field (budget) | 1 | 0 |" in md and "the ceiling of the model grid" in md
    with pytest.raises(evaluate.TriflowError, match="reference mode only"):
        evaluate.evaluate_file(str(src), models, resolution=64, faces=40, peers=[], ceiling=True)
    with pytest.raises(SystemExit):
        evaluate.main([str(src), "--faces", "40", "--ceiling", "--out", str(tmp_path / "o")])
    assert "--ceiling needs the artist meshes" in capsys.readouterr().err


def test_chamfer_ratios_and_the_faithful_subset():
    """Per input, a method's Chamfer over Decimate's where Decimate lands within 2 % of the
    budget; the faithful subset is the inputs so flagged; a mesh in two parts or open is
    not one closed part."""
    rows = []
    for name, dec_err, dec_ch, ch, faithful in [("a", 0.0, 1.0, 0.5, True), ("b", 0.01, 2.0, 4.0, False),
                                                ("c", 0.10, 1.0, 9.0, True)]:
        rows += [{"input": name, "method": "blender decimate", "face_error": dec_err, "chamfer": dec_ch,
                  "faithful": faithful},
                 {"input": name, "method": "x", "face_error": 0.0, "chamfer": ch, "faithful": faithful}]
    assert evaluate.chamfer_ratios(rows, "x").tolist() == [0.5, 2.0]          # c: Decimate missed the budget
    assert evaluate.chamfer_ratios(rows, "x", faithful_only=True).tolist() == [0.5]
    box = trimesh_box()
    V, F = box
    assert evaluate.one_closed_part(V, F)
    assert not evaluate.one_closed_part(V, F[1:])                               # a hole
    assert not evaluate.one_closed_part(np.concatenate([V, V + 5]), np.concatenate([F, F + len(V)]))


def trimesh_box():
    import trimesh
    b = trimesh.creation.box((1, 1, 1))
    return np.asarray(b.vertices), np.asarray(b.faces)


def test_the_clean_set_is_the_datas_closed_one_part_meshes(tmp_path, capsys):
    """clean_files: of the split's files present in a data folder, those whose artist mesh is
    one closed part and within the face limit, either split; ``--clean`` chooses the inputs."""
    from triflow.training.split import SPLIT_FILE, read_split
    names = sorted(read_split(SPLIT_FILE))[:4]
    V, F = trimesh_box()
    meshes = {names[0]: (V, F), names[1]: (V, F[1:]),                      # closed; open
              names[2]: (np.concatenate([V, V + 5]), np.concatenate([F, F + len(V)]))}   # two parts
    for name, (v, f) in meshes.items():                                     # names[3]: absent
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        write_mesh(str(tmp_path / name), v, f)
    assert evaluate.clean_files(str(tmp_path)) == [str(tmp_path / names[0])]
    assert evaluate.clean_files(str(tmp_path), most_faces=11) == []         # the box has 12
    with pytest.raises(SystemExit):
        evaluate.main(["--clean", str(tmp_path / names[0]), "--out", str(tmp_path / "o")])
    assert "--clean chooses the inputs" in capsys.readouterr().err
