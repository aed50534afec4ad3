"""The ``reddeform`` command line: demo, deform, exit codes, no output on failure."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
from helpers import stand_in_solve

import reddeform_jax as rd
from reddeform_jax import cli
from reddeform_jax._io.scan import face_normals_at_vertices


@pytest.fixture
def mesh_path(tmp_path):
    path = tmp_path / "sphere.off"
    trimesh.creation.icosphere(subdivisions=1).export(path)  # 42 vertices
    return path


def _handles(tmp_path, data, name="h.json"):
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return path


GOOD = {"handles": [
    {"vertices": [0, 1, 2],
     "transform": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.2], [0, 0, 0, 1]]},
    {"vertices": [10, 11], "targets": [[0.1, 0.2, 0.3], [0.1, 0.3, 0.3]]},
]}


@pytest.mark.slow
def test_demo_writes_both_files(tmp_path, capsys):
    assert cli.main(["demo", "--out", str(tmp_path / "demo")]) == 0
    out = capsys.readouterr().out
    for name in ("deformed.obj", "before_after.png"):
        assert (tmp_path / "demo" / name).stat().st_size > 1000
    assert "nodes" in out and "handle error" in out and "time" in out
    assert "converged" in out and "iterations" in out and "energy" in out
    deformed = trimesh.load(tmp_path / "demo" / "deformed.obj", process=False)
    assert len(deformed.vertices) > 1000
    assert (tmp_path / "demo" / "before_after.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


BAD_CASES = {
    "missing mesh": (lambda t, m: ["deform", str(t / "no.obj"), "--handles", "{h}"], "not found"),
    "unreadable mesh": (lambda t, m: ["deform", str(_garbage(t)), "--handles", "{h}"],
                        "cannot read"),
    "missing handles": (lambda t, m: ["deform", str(m), "--handles", str(t / "no.json")],
                        "not found"),
}


def _garbage(tmp_path):
    p = tmp_path / "garbage.ply"
    p.write_bytes(b"\x00\x01\x02 not a mesh")
    return p


HANDLE_ERRORS = [
    ("{not json", "not valid JSON"),
    ({"nohandles": []}, '"handles"'),
    ({"handles": []}, "non-empty"),
    ({"handles": [{"vertices": [0, 999], "targets": [[0, 0, 0], [0, 0, 0]]}]}, "out of range"),
    ({"handles": [{"vertices": [-1], "targets": [[0, 0, 0]]}]}, "out of range"),
    ({"handles": [{"vertices": [1.5], "targets": [[0, 0, 0]]}]}, "not an integer"),
    ({"handles": [{"vertices": [0], "targets": [[0, 0]]}]}, "rows of"),
    ({"handles": [{"vertices": [0, 1], "targets": [[0, 0, 0]]}]}, "rows of"),
    ({"handles": [{"vertices": [0], "transform": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}]}, "4x4"),
    ('{"handles": [{"vertices": [0], "targets": [[NaN, 0, 0]]}]}', "NaN"),
    ('{"handles": [{"vertices": [0], "transform": [[Infinity,0,0,0],[0,1,0,0],[0,0,1,0],'
     '[0,0,0,1]]}]}', "NaN or inf"),
    ({"handles": [{"vertices": [0], "targets": [[0, 0, 0]], "transform": GOOD["handles"][0]
                   ["transform"]}]}, "exactly one"),
    ({"handles": [{"vertices": [0]}]}, "exactly one"),
    ({"handles": [{"vertices": [0, 1], "targets": [[0, 0, 0]] * 2},
                  {"vertices": [1], "targets": [[0, 0, 0]]}]}, "already appears in handles"),
    ({"handles": [{"vertices": [3, 3], "targets": [[0, 0, 0]] * 2}]}, "same handle"),
    ({"handles": [{"vertices": [0], "targets": [["a", 0, 0]]}]}, "numbers"),
]


def _run(argv, capsys):
    code = cli.main(argv)
    captured = capsys.readouterr()
    return code, captured.err


def _assert_one_line_error(err, message):
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    assert message in lines[0], lines[0]


@pytest.mark.parametrize("data, message", HANDLE_ERRORS)
def test_bad_handles_exit_2_and_write_nothing(tmp_path, mesh_path, capsys, data, message):
    h = _handles(tmp_path, data)
    out = tmp_path / "out.obj"
    code, err = _run(["deform", str(mesh_path), "--handles", str(h), "--out", str(out),
                      "--png", str(tmp_path / "p.png")], capsys)
    assert code == 2
    _assert_one_line_error(err, message)
    assert not out.exists() and not (tmp_path / "p.png").exists()


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_files_exit_2_and_keep_existing_output(tmp_path, mesh_path, capsys, case):
    make, message = BAD_CASES[case]
    h = _handles(tmp_path, GOOD)
    out = tmp_path / "out.obj"
    out.write_text("precious")
    argv = [a.replace("{h}", str(h)) for a in make(tmp_path, mesh_path)] + ["--out", str(out)]
    code, err = _run(argv, capsys)
    assert code == 2
    _assert_one_line_error(err, message)
    assert out.read_text() == "precious"


@pytest.mark.parametrize(
    "extra, message",
    [(["--nodes", "0"], "num_nodes must be positive"),
     (["--nodes", "43"], "distinct points"),
     (["--nodes", "x"], "invalid int value"),
     (["--weight", "bogus"], "invalid choice"),
     (["--solver", "bogus"], "invalid choice"),
     (["--png", "picture.jpg"], "must end in one of .png")],
)
def test_bad_options_exit_2(tmp_path, mesh_path, capsys, extra, message):
    h = _handles(tmp_path, GOOD)
    out = tmp_path / "out.obj"
    code, err = _run(["deform", str(mesh_path), "--handles", str(h), "--out", str(out)] + extra,
                     capsys)
    assert code == 2
    _assert_one_line_error(err, message)
    assert not out.exists()


def test_output_folder_must_exist(tmp_path, mesh_path, capsys):
    h = _handles(tmp_path, GOOD)
    code, err = _run(["deform", str(mesh_path), "--handles", str(h), "--out",
                      str(tmp_path / "nowhere" / "out.obj")], capsys)
    assert code == 2
    _assert_one_line_error(err, "does not exist")


def test_missing_required_option_is_one_line(capsys):
    assert cli.main(["deform", "mesh.obj"]) == 2
    _assert_one_line_error(capsys.readouterr().err, "required")


def test_help_exits_0(capsys):
    assert cli.main(["deform", "--help"]) == 0
    assert "--handles" in capsys.readouterr().out


def test_choices_are_the_librarys_own_aliases():
    """--energy, --method, --solver and --weight, and the fit's --data and --robust, offer
    what the library registers and nothing else. The parser names them itself
    (`reddeform_jax._app.choices`): it runs before the library is loaded."""
    from reddeform_jax._energy import registry as energies
    from reddeform_jax._energy.abstract import METHODS
    from reddeform_jax._solvers import solve as solvers
    from reddeform_jax._solvers.fit import DATA_TERMS
    from reddeform_jax._terms.robust import KERNELS
    from reddeform_jax._weights import registry as families

    assert cli.ENERGIES == tuple(energies.ENERGIES) and set(cli.ENERGIES) == set(
        energies.ENERGY_CLASSES)
    assert cli.SOLVERS == rd.SOLVERS and set(cli.SOLVERS) == set(solvers.SOLVER_CLASSES)
    assert cli.WEIGHTS == tuple(rd.WEIGHT_FAMILIES) and set(cli.WEIGHTS) == set(
        families.FAMILIES)
    assert cli.METHODS == METHODS
    commands = next(a for a in cli._parser()._actions if a.dest == "command").choices
    offered = {a.dest: tuple(a.choices) for a in commands["deform"]._actions if a.choices}
    assert offered["energy"] == tuple(rd.ENERGIES) and offered["solver"] == rd.SOLVERS
    assert offered["weight"] == tuple(rd.WEIGHT_FAMILIES) and offered["method"] == METHODS
    offered = {a.dest: tuple(a.choices) for a in commands["fit"]._actions if a.choices}
    assert offered["data"] == DATA_TERMS and offered["robust"] == (*KERNELS, "none")


def test_subprocess_bad_json_exits_2_without_traceback(tmp_path, mesh_path):
    h = _handles(tmp_path, "{oops")
    out = tmp_path / "out.obj"
    out.write_text("precious")
    r = subprocess.run(
        [sys.executable, "-m", "reddeform_jax", "deform", str(mesh_path), "--handles", str(h),
         "--out", str(out)], capture_output=True, text=True, stdin=subprocess.DEVNULL,
        timeout=120,
    )
    assert r.returncode == 2
    _assert_one_line_error(r.stderr, "not valid JSON")
    assert out.read_text() == "precious"


def test_not_converged_exits_3_and_writes_nothing(tmp_path, mesh_path, capsys, monkeypatch):
    monkeypatch.setattr(rd, "solve", stand_in_solve(False), raising=False)
    h = _handles(tmp_path, GOOD)
    out = tmp_path / "out.obj"
    out.write_text("precious")
    code, err = _run(["deform", str(mesh_path), "--handles", str(h), "--out", str(out),
                      "--png", str(tmp_path / "p.png"), "--nodes", "10"], capsys)
    assert code == 3
    _assert_one_line_error(err, "did not converge")
    assert rd.RESULTS[rd.RESULTS.max_steps_reached] in err  # the reason, on the same line
    assert out.read_text() == "precious" and not (tmp_path / "p.png").exists()


def test_deform_wiring_with_a_stand_in_solver(tmp_path, mesh_path, capsys, monkeypatch):
    """The CLI around the solve (load, parse, deform, write) with a stand-in solve."""
    monkeypatch.setattr(rd, "solve", stand_in_solve(True), raising=False)
    h = _handles(tmp_path, GOOD)
    out = tmp_path / "out.ply"
    code = cli.main(["deform", str(mesh_path), "--handles", str(h), "--out", str(out),
                     "--nodes", "10", "--quiet"])
    assert code == 0
    assert capsys.readouterr().out == ""
    m = trimesh.load(out, process=False)
    np.testing.assert_allclose(m.vertices, trimesh.load(mesh_path, process=False).vertices,
                               atol=1e-6)  # identity transforms: the rest shape


def test_deform_solves_and_writes(tmp_path, capsys):
    bar = trimesh.creation.box(extents=(2.0, 0.5, 0.5)).subdivide_to_size(0.25)
    mesh_path = tmp_path / "bar.obj"
    bar.export(mesh_path)
    v = np.asarray(trimesh.load(mesh_path, process=False).vertices)
    left = np.flatnonzero(v[:, 0] < v[:, 0].min() + 1e-9).tolist()
    right = np.flatnonzero(v[:, 0] > v[:, 0].max() - 1e-9).tolist()
    lift = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.3], [0, 0, 0, 1]]
    h = _handles(tmp_path, {"handles": [
        {"vertices": left, "transform": np.eye(4).tolist()},
        {"vertices": right, "transform": lift},
    ]})
    out, png = tmp_path / "out.obj", tmp_path / "p.png"
    code = cli.main(["deform", str(mesh_path), "--handles", str(h), "--out", str(out),
                     "--nodes", "20", "--png", str(png)])
    assert code == 0, capsys.readouterr().err
    after = np.asarray(trimesh.load(out, process=False).vertices)
    assert after.shape == v.shape
    diag = np.linalg.norm(np.ptp(v, axis=0))
    np.testing.assert_allclose(after[right, 2], v[right, 2] + 0.3, atol=2e-2 * diag)
    np.testing.assert_allclose(after[left], v[left], atol=2e-2 * diag)
    assert png.read_bytes()[:4] == b"\x89PNG"


# ---------------------------------------------------------------------------------------
# Destinations are checked before any work, outputs are committed together


def _good_run(tmp_path, mesh_path, *extra):
    h = _handles(tmp_path, GOOD)
    return ["deform", str(mesh_path), "--handles", str(h), "--nodes", "10", *extra]


def test_unwritable_png_is_refused_before_any_work(tmp_path, mesh_path, capsys, monkeypatch):
    def no_solve(*a, **k):
        raise AssertionError("the solve must not start")

    monkeypatch.setattr(rd, "solve", no_solve, raising=False)
    out = tmp_path / "out.obj"
    code, err = _run(_good_run(tmp_path, mesh_path, "--out", str(out), "--png", "/proc/p.png"),
                     capsys)
    assert code == 2
    _assert_one_line_error(err, "cannot write --png /proc/p.png")
    assert ".tmp" not in err
    assert not out.exists()


def test_a_failed_second_write_leaves_no_first_file(tmp_path, mesh_path, capsys, monkeypatch):
    """The OBJ is committed only with the PNG: a failure on the way to the PNG undoes it,
    and an existing OBJ comes back unchanged."""
    monkeypatch.setattr(rd, "solve", stand_in_solve(True), raising=False)
    real_replace = cli.os.replace

    def replace(src, dst):
        if str(dst).endswith(".png"):
            raise OSError(28, "No space left on device")
        return real_replace(src, dst)

    monkeypatch.setattr(cli.os, "replace", replace)
    fresh, kept = tmp_path / "fresh.obj", tmp_path / "kept.obj"
    kept.write_text("precious")
    for out in (fresh, kept):
        code, err = _run(_good_run(tmp_path, mesh_path, "--out", str(out), "--png",
                                   str(tmp_path / "p.png")), capsys)
        assert code == 2
        _assert_one_line_error(err, "No space left")
    assert not fresh.exists() and kept.read_text() == "precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["h.json", "kept.obj", "sphere.off"]


def test_commit_outputs_is_all_or_nothing_on_an_interrupt(tmp_path, monkeypatch):
    a, b = tmp_path / "a.obj", tmp_path / "b.png"
    b.write_bytes(b"old")
    real_replace, calls = cli.os.replace, []

    def replace(src, dst):
        calls.append(dst)
        if len(calls) == 2:  # Ctrl-C between the two renames
            raise KeyboardInterrupt
        return real_replace(src, dst)

    monkeypatch.setattr(cli.os, "replace", replace)
    with pytest.raises(KeyboardInterrupt):
        cli.commit_outputs([(a, b"new a"), (b, b"new b")])
    assert not a.exists() and b.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.png"]
    monkeypatch.setattr(cli.os, "replace", real_replace)
    assert cli.commit_outputs([(a, b"new a"), (b, b"new b")]) == [a, b]
    assert a.read_bytes() == b"new a" and b.read_bytes() == b"new b"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.obj", "b.png"]


@pytest.mark.parametrize("spelling", ["same", "dot", "symlink", "hardlink"])
def test_out_must_not_be_the_input_mesh(tmp_path, mesh_path, capsys, monkeypatch, spelling):
    monkeypatch.setattr(rd, "solve", stand_in_solve(True), raising=False)
    monkeypatch.chdir(tmp_path)
    obj = tmp_path / "x.obj"
    trimesh.load(mesh_path, process=False).export(obj)
    before = obj.read_bytes()
    out = {"same": "x.obj", "dot": "./sub/../x.obj", "symlink": "link.obj",
           "hardlink": "hard.obj"}[spelling]
    (tmp_path / "sub").mkdir()
    if spelling == "symlink":
        (tmp_path / "link.obj").symlink_to(obj)
    if spelling == "hardlink":
        (tmp_path / "hard.obj").hardlink_to(obj)
    h = _handles(tmp_path, GOOD)
    code, err = _run(["deform", "x.obj", "--handles", str(h), "--out", out, "--nodes", "10"],
                     capsys)
    assert code == 2
    _assert_one_line_error(err, "is the input mesh")
    assert obj.read_bytes() == before


def test_png_must_not_be_the_out_file(tmp_path, mesh_path, capsys, monkeypatch):
    monkeypatch.setattr(rd, "solve", stand_in_solve(True), raising=False)
    picture = tmp_path / "p.png"
    picture.write_bytes(b"precious")
    (tmp_path / "out.obj").symlink_to(picture)
    code, err = _run(_good_run(tmp_path, mesh_path, "--out", str(tmp_path / "out.obj"),
                               "--png", str(picture)), capsys)
    assert code == 2
    _assert_one_line_error(err, "are the same file")
    assert picture.read_bytes() == b"precious"


@pytest.mark.parametrize("handles", [
    [{"vertices": [3, 3], "targets": [[0, 0, 0], [1, 1, 1]]}],
    [{"vertices": [3], "targets": [[0, 0, 0]]}, {"vertices": [3], "targets": [[1, 1, 1]]}],
    [{"vertices": [3], "transform": np.eye(4).tolist()},
     {"vertices": [3, 4], "targets": [[1, 1, 1], [0, 0, 0]]}],
])
def test_a_vertex_with_two_targets_is_refused(tmp_path, mesh_path, capsys, handles):
    h = _handles(tmp_path, {"handles": handles})
    out = tmp_path / "out.obj"
    code, err = _run(["deform", str(mesh_path), "--handles", str(h), "--out", str(out)], capsys)
    assert code == 2
    _assert_one_line_error(err, "vertex 3 already appears in")
    assert not out.exists()


# ---------------------------------------------------------------------------------------
# Every offered weight works with the default energy


def _checking_solve(seen):
    """A stand-in solve that refuses what the real one would refuse for the energy,
    method and quadrature it is given (abstractly: nothing is computed)."""
    import jax

    def solve(model, sources, targets, energy="generalized", solver="gauss_newton",
              method="analytic", quadrature=None, **kw):
        jax.eval_shape(lambda m: rd.energy_moments(m, kind=energy, method=method,
                                                   quadrature=quadrature), model)
        seen[model.weight] = (energy, method, quadrature)
        return stand_in_solve(True)(model, sources, targets)

    return solve


def test_every_weight_gets_an_energy_and_method_that_exist(tmp_path, capsys, monkeypatch):
    seen = {}
    monkeypatch.setattr(rd, "solve", _checking_solve(seen), raising=False)
    bar = trimesh.creation.box(extents=(4, 1, 1)).subdivide_to_size(0.5)
    path = tmp_path / "bar.obj"
    bar.export(path)
    h = _handles(tmp_path, GOOD)
    for weight in ("gaussian", "wendland", "embedded", "cells"):
        code, err = _run(["deform", str(path), "--handles", str(h), "--out",
                          str(tmp_path / f"{weight}.obj"), "--weight", weight, "--quiet"], capsys)
        assert code == 0, err
    # The generalized energy integrates over the mesh's surface, area-weighted.
    for weight in ("gaussian", "wendland", "embedded"):
        energy, method, rule = seen[weight]
        assert (energy, method) == ("generalized", "quadrature") and isinstance(rule, rd.PointSet)
        np.testing.assert_allclose(np.asarray(rule.weights) * bar.area,
                                   (bar.faces_sparse @ bar.area_faces) / 3, rtol=1e-9)
    assert seen["cells"][:2] == ("botsch", "analytic")
    code, err = _run(["deform", str(path), "--handles", str(h), "--out",
                      str(tmp_path / "closed.obj"), "--method", "analytic", "--quiet"], capsys)
    assert code == 0, err
    assert seen["gaussian"] == ("generalized", "analytic", None)  # all of space, closed form


def test_explicit_method_without_a_closed_form_is_bad_input(tmp_path, mesh_path, capsys):
    h = _handles(tmp_path, GOOD)
    code, err = _run(["deform", str(mesh_path), "--handles", str(h), "--out",
                      str(tmp_path / "o.obj"), "--weight", "wendland", "--method", "analytic",
                      "--nodes", "10"], capsys)
    assert code == 2
    _assert_one_line_error(err, "not defined for weight='wendland'")


@pytest.mark.slow
def test_every_weight_solves_by_default(tmp_path, capsys):
    """The real solve for each weight family on the hostile-input sweep's bar (about 15 s
    of compilation each)."""
    path, h = _bar_files(tmp_path, 0.5)
    rest = np.asarray(trimesh.load(path, process=False).vertices)
    x = rest[:, 0]
    for weight in ("gaussian", "wendland", "embedded", "cells"):
        out = tmp_path / f"{weight}.obj"
        code, err = _run(["deform", str(path), "--handles", str(h), "--out", str(out),
                          "--weight", weight, "--nodes", "40", "--quiet"], capsys)
        assert code == 0, (weight, err)
        lifted = np.asarray(trimesh.load(out, process=False).vertices)[x > 1.99, 2]
        np.testing.assert_allclose(lifted, rest[x > 1.99, 2] + 0.5, atol=0.05)


# ---------------------------------------------------------------------------------------
# Warnings, progress


def _two_spheres(tmp_path):
    """Two icospheres 100 apart in one mesh file (an energy graph in two pieces) and a
    handle file with one vertex on each."""
    a = trimesh.creation.icosphere(subdivisions=1)
    b = a.copy()
    b.apply_translation([100.0, 0, 0])
    path = tmp_path / "two.obj"
    trimesh.util.concatenate([a, b]).export(path)
    h = _handles(tmp_path, {"handles": [{"vertices": [0], "targets": [[0, 0, 1]]},
                                        {"vertices": [50], "targets": [[100, 0, 1]]}]})
    return path, h


def test_disconnected_graph_warning_is_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(rd, "solve", stand_in_solve(True), raising=False)
    path, h = _two_spheres(tmp_path)
    code = cli.main(["deform", str(path), "--handles", str(h), "--out", str(tmp_path / "o.obj"),
                     "--nodes", "20"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("reddeform: warning: the energy graph has 2 connected")


def test_progress_is_one_line_per_phase(tmp_path, mesh_path, capsys, monkeypatch):
    monkeypatch.setattr(rd, "solve", stand_in_solve(True), raising=False)
    code = cli.main(_good_run(tmp_path, mesh_path, "--out", str(tmp_path / "o.obj"), "--png",
                              str(tmp_path / "p.png")))
    out = capsys.readouterr().out.splitlines()
    assert code == 0
    phases = [line for line in out if " ... " in line]
    assert [p.split(" ...")[0].split(":")[0] for p in phases] == ["model", "solve", "picture"]
    assert all(line.rstrip().endswith(("s", ")")) for line in phases)
    assert "converged in 7 steps" in phases[1]


def _refuse(*args, **kwargs):
    raise AssertionError("a stored program's run built its model or traced its solve")


@pytest.mark.slow
def test_a_repeated_run_builds_no_model_and_traces_no_solve(tmp_path, mesh_path, capsys,
                                                            monkeypatch):
    """A second run with the same mesh, handle vertices and settings runs the stored
    program: neither the model nor the solve is built again (both would fail here), and
    new targets for the same vertices are solved by the same program."""
    cache = tmp_path / "cache"
    h = _handles(tmp_path, GOOD)

    def run(out, handles=h):
        args = cli._parser().parse_args(["deform", str(mesh_path), "--handles", str(handles),
                                         "--nodes", "10", "--out", str(out)])
        assert cli.deform_command(args, cache=cache) == 0
        return capsys.readouterr().out, np.asarray(trimesh.load(out, process=False).vertices)

    first, a = run(tmp_path / "a.obj")
    monkeypatch.setattr(rd, "solve", _refuse)
    monkeypatch.setattr(rd.ReducedModel, "from_mesh", _refuse)
    second, b = run(tmp_path / "b.obj")
    assert "kept with the stored solve program" in second and "kept" not in first
    assert first.splitlines()[2].split(" ...")[0] == second.splitlines()[2].split(" ...")[0]
    np.testing.assert_array_equal(a, b)
    higher = json.loads(json.dumps(GOOD))  # the same vertices, lifted by 0.1 instead of 0.2
    higher["handles"][0]["transform"][2][3] = 0.1
    _, c = run(tmp_path / "c.obj", _handles(tmp_path, higher, "h2.json"))
    rest = np.asarray(trimesh.load(mesh_path, process=False).vertices)
    np.testing.assert_allclose(c[[0, 1, 2], 2] - rest[[0, 1, 2], 2], 0.1, atol=0.02)
    assert len(list((cache / "programs").iterdir())) == 1


def test_a_stored_program_repeats_the_warnings_of_its_model(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(rd, "solve", stand_in_solve(True), raising=False)
    path, h = _two_spheres(tmp_path)
    args = cli._parser().parse_args(["deform", str(path), "--handles", str(h), "--out",
                                     str(tmp_path / "o.obj"), "--nodes", "20", "--quiet"])
    for _ in range(2):
        assert cli.deform_command(args, cache=tmp_path / "cache") == 0
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and "the energy graph has 2 connected" in lines[0], lines
        monkeypatch.setattr(rd.ReducedModel, "from_mesh", _refuse)


def test_help_documents_the_cache_and_exit_statuses(capsys):
    assert cli.main(["--help"]) == 0
    text = capsys.readouterr().out
    assert "REDDEFORM_CACHE_DIR" in text and "130" in text and "XDG_CACHE_HOME" in text
    assert cli.main(["deform", "--help"]) == 0
    text = capsys.readouterr().out
    assert "--no-cache" in text and "--method" in text and "REDDEFORM_CACHE_DIR" in text


def test_cache_dir_from_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path))
    assert cli.cache_dir({}) == tmp_path / ".cache" / "reddeform_jax" / "jax"
    assert cli.cache_dir({"XDG_CACHE_HOME": "/x"}) == Path("/x/reddeform_jax/jax")
    assert cli.cache_dir({"XDG_CACHE_HOME": "relative"}) == (
        tmp_path / ".cache" / "reddeform_jax" / "jax")  # invalid by the XDG spec: ignored
    env = {"XDG_CACHE_HOME": "/x", "REDDEFORM_CACHE_DIR": "/y/z"}
    assert cli.cache_dir(env) == Path("/y/z")
    assert cli.cache_dir({"REDDEFORM_CACHE_DIR": "off"}) is None
    assert cli.cache_dir({"REDDEFORM_CACHE_DIR": "OFF"}) is None


# ---------------------------------------------------------------------------------------
# Subprocesses: Ctrl-C, the compilation cache


# ``python -m reddeform_jax ARGS``, with Python's own Ctrl-C handler installed even where
# the test runner's process ignores SIGINT (a child inherits that, and Python then leaves
# SIGINT ignored).
_AS_MAIN = ("import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler);"
            " sys.argv[0] = 'reddeform'; runpy.run_module('reddeform_jax', run_name='__main__',"
            " alter_sys=True)")


def _cli_process(args, env):
    return subprocess.Popen(
        [sys.executable, "-c", _AS_MAIN, *args], env=env, stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def _env(**extra):
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(Path(rd.__file__).parents[1]),
                                                      env.get("PYTHONPATH")]))
    env.update(extra)
    return env


def _bar_files(tmp_path, edge):
    bar = trimesh.creation.box(extents=(4, 1, 1)).subdivide_to_size(edge)
    path = tmp_path / "bar.obj"
    bar.export(path)
    x = np.asarray(bar.vertices)[:, 0]
    h = _handles(tmp_path, {"handles": [
        {"vertices": np.flatnonzero(x < -1.99).tolist(), "transform": np.eye(4).tolist()},
        {"vertices": np.flatnonzero(x > 1.99).tolist(),
         "transform": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.5], [0, 0, 0, 1]]},
    ]})
    return path, h


def test_sigint_during_the_solve_exits_130_with_one_line(tmp_path):
    mesh, h = _bar_files(tmp_path, 0.1)  # 10k vertices, 200 nodes: compiling takes seconds
    out, png = tmp_path / "out.obj", tmp_path / "p.png"
    p = _cli_process(["deform", str(mesh), "--handles", str(h), "--out", str(out), "--png",
                      str(png)], _env(REDDEFORM_CACHE_DIR="off"))
    seen = ""
    deadline = time.monotonic() + 120
    while "solve:" not in seen and time.monotonic() < deadline:  # the solve's phase began
        char = p.stdout.read(1)
        if not char:
            break
        seen += char
    assert "solve:" in seen, seen + p.stderr.read()
    p.send_signal(signal.SIGINT)
    rest, err = p.communicate(timeout=120)
    assert p.returncode == 130, (seen + rest, err)
    assert err.strip() == "reddeform: interrupted", err
    assert sorted(f.name for f in tmp_path.iterdir()) == ["bar.obj", "h.json"]


# Runs the command line in this process with `use_quick_compiles` watched: whether JAX's
# backend already existed when it was called (then its flag would change nothing).
_WATCH_QUICK = ("import os, sys; from jax._src import xla_bridge; from reddeform_jax import cli;"
                " from reddeform_jax._app import compiler; seen = [];"
                " real = compiler.use_quick_compiles;"
                " compiler.use_quick_compiles = lambda *a: seen.append("
                "xla_bridge.backends_are_initialized()) or real(*a);"
                " code = cli.main(sys.argv[1:]); print(code, seen, os.environ['XLA_FLAGS'])")


@pytest.mark.slow
def test_a_small_deform_sets_its_quick_compiles_before_the_backend_starts(tmp_path):
    mesh, h = _bar_files(tmp_path, 0.5)
    env = _env(XLA_FLAGS="")  # without the suite's own level-0 flag
    r = subprocess.run(
        [sys.executable, "-c", _WATCH_QUICK, "deform", str(mesh), "--handles", str(h),
         "--out", str(tmp_path / "o.obj"), "--nodes", "30", "--quiet", "--no-cache"],
        env=env, capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    code, seen, flags = r.stdout.strip().splitlines()[-1].split(" ", 2)
    assert code == "0" and seen == "[False]"
    assert "--xla_backend_optimization_level=0" in flags.split()


@pytest.mark.slow
def test_a_second_run_compiles_nothing_new(tmp_path):
    mesh, h = _bar_files(tmp_path, 0.5)
    cache = tmp_path / "cache"
    env = _env(REDDEFORM_CACHE_DIR=str(cache))
    args = ["deform", str(mesh), "--handles", str(h), "--out", str(tmp_path / "o.obj"),
            "--nodes", "30"]
    outputs, entries = [], []
    for _ in range(2):
        p = _cli_process(args, env)
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
        outputs.append(out)
        entries.append(sorted(f.name for f in cache.iterdir()))
    assert len(entries[0]) > 2 and "programs" in entries[0]
    assert entries[1] == entries[0]  # nothing new written by the second run
    assert len(list((cache / "programs").iterdir())) == 1
    assert "now cached" in outputs[0]
    assert "compiling" not in outputs[1] and "loaded from the cache" in outputs[1]
    assert "kept with the stored solve program" in outputs[1]


def test_no_cache_flag_writes_no_cache(tmp_path, mesh_path, capsys, monkeypatch):
    monkeypatch.setattr(rd, "solve", stand_in_solve(True), raising=False)
    monkeypatch.setenv("REDDEFORM_CACHE_DIR", str(tmp_path / "cache"))
    assert cli.main(_good_run(tmp_path, mesh_path, "--out", str(tmp_path / "o.obj"),
                              "--no-cache", "--quiet")) == 0
    assert not (tmp_path / "cache").exists()


def _fit_files(tmp_path, shift=0.0):
    """The 42-vertex sphere and a scan of it (a slightly larger sphere, points with
    normals), moved by `shift` along x."""
    source = tmp_path / "sphere.off"
    trimesh.creation.icosphere(subdivisions=1).export(source)
    scan = trimesh.creation.icosphere(subdivisions=2)
    points = 1.05 * np.asarray(scan.vertices) + [shift, 0.0, 0.0]
    target = tmp_path / "scan.xyz"
    np.savetxt(target, np.hstack([points, np.asarray(scan.vertex_normals)]))
    return source, target


@pytest.mark.slow
def test_a_second_fit_compiles_nothing_new(tmp_path):
    """As `deform`: the fit's program is stored (its closest points searched inside it,
    with no host callback) and a second run with a moved scan of as many points loads it
    and compiles nothing; the same answer as the fit called directly."""
    source, target = _fit_files(tmp_path)
    cache = tmp_path / "cache"
    env = _env(REDDEFORM_CACHE_DIR=str(cache))
    outputs, entries = [], []
    for shift in (0.0, 0.01):
        moved = tmp_path / f"scan{shift}.xyz"
        data = np.loadtxt(target)
        data[:, 0] += shift
        np.savetxt(moved, data)
        args = ["fit", str(source), str(moved), "--out", str(tmp_path / f"fit{shift}.obj"),
                "--nodes", "8"]
        p = _cli_process(args, env)
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
        outputs.append(out)
        entries.append(sorted(f.name for f in cache.iterdir()))
    assert entries[1] == entries[0] and len(list((cache / "programs").iterdir())) == 1
    assert "now cached" in outputs[0]
    assert "compiling" not in outputs[1] and "loaded from the cache" in outputs[1]
    mesh = trimesh.load(source, process=False)
    v = np.asarray(mesh.vertices)
    model = rd.ReducedModel.from_mesh(v, np.asarray(mesh.faces), num_nodes=8, seed=0)
    scan = np.loadtxt(tmp_path / "scan0.01.xyz")
    direct = rd.fit(model, v, scan[:, :3], target_normals=scan[:, 3:], robust="welsch",
                    source_normals=face_normals_at_vertices(v, np.asarray(mesh.faces)))
    written = trimesh.load(tmp_path / "fit0.01.obj", process=False)
    np.testing.assert_allclose(np.asarray(written.vertices), np.asarray(direct.points),
                               atol=1e-6)


@pytest.mark.parametrize("shift, rounds, reason", [
    pytest.param(0.0, 1, "max_iterations", marks=pytest.mark.slow),
    pytest.param(50.0, 3, "no_correspondences", marks=pytest.mark.slow),
])
def test_fit_that_does_not_converge_exits_3_and_writes_nothing(tmp_path, capsys, shift,
                                                               rounds, reason):
    """As `deform` on a solve that did not converge: exit 3, one line on stderr naming the
    reason, the existing output untouched and no picture (out of rounds: one round cannot
    settle; no correspondences: the scan lies beyond the distance gate)."""
    source, target = _fit_files(tmp_path, shift)
    out, png = tmp_path / "fitted.obj", tmp_path / "fit.png"
    out.write_text("keep me")
    code = cli.main(["fit", str(source), str(target), "--out", str(out), "--png", str(png),
                     "--nodes", "8", "--max-iterations", str(rounds), "--no-cache",
                     "--quiet"])  # fmt: skip
    assert code == cli.EXIT_NOT_CONVERGED == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("reddeform: error: the fit did not converge")
    assert reason in err[0] and "nothing written" in err[0]
    assert out.read_text() == "keep me" and not png.exists()
    assert not [p for p in tmp_path.iterdir() if p.name not in
                {"sphere.off", "scan.xyz", "fitted.obj"}]  # no temporary files left


def test_importing_the_command_line_loads_neither_jax_nor_the_library():
    """A run that finds its program stored needs JAX, trimesh and a few modules of its own;
    the parser loads nothing of the library (its names load on first use)."""
    code = ("import sys, reddeform_jax.cli as c; c._parser();"
            " print(sorted(m for m in sys.modules if m.split('.')[0] in"
            " ('jax', 'equinox', 'optimistix', 'lineax', 'jaxopt', 'scipy', 'trimesh')"
            " or m.startswith('reddeform_jax.')))")
    r = subprocess.run([sys.executable, "-c", code], env=_env(), capture_output=True,
                       text=True, stdin=subprocess.DEVNULL, timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == [
        "['reddeform_jax._app',", "'reddeform_jax._app.choices',",
        "'reddeform_jax._app.fit_command',", "'reddeform_jax.cli']"], r.stdout
