"""The ``reddeform`` command line: demo, deform, exit codes, no output on failure."""

import json
import subprocess
import sys
import types

import numpy as np
import pytest
import trimesh

import reddeform_jax as rd
from reddeform_jax import cli


@pytest.fixture(autouse=True)
def _no_compilation_cache(monkeypatch):
    """In-process runs leave JAX's cache settings alone (they are per process); the cache
    is tested in subprocesses."""
    monkeypatch.setenv("REDDEFORM_CACHE_DIR", "off")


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


def _fake_solve(converged):
    def solve(model, sources, targets, energy="generalized", solver="gauss_newton", **kw):
        assert sources.shape == targets.shape and sources.shape[1] == 3
        transforms = rd.RigidTransforms.identity(model.num_nodes)
        return types.SimpleNamespace(
            transforms=transforms, converged=np.array(converged), num_steps=np.array(7),
            energy=np.array(0.5), max_handle_error=np.array(0.25),
        )
    return solve


def test_not_converged_exits_3_and_writes_nothing(tmp_path, mesh_path, capsys, monkeypatch):
    monkeypatch.setattr(rd, "solve", _fake_solve(False), raising=False)
    h = _handles(tmp_path, GOOD)
    out = tmp_path / "out.obj"
    out.write_text("precious")
    code, err = _run(["deform", str(mesh_path), "--handles", str(h), "--out", str(out),
                      "--png", str(tmp_path / "p.png"), "--nodes", "10"], capsys)
    assert code == 3
    _assert_one_line_error(err, "did not converge")
    assert out.read_text() == "precious" and not (tmp_path / "p.png").exists()


def test_deform_wiring_with_a_stand_in_solver(tmp_path, mesh_path, capsys, monkeypatch):
    """The CLI around the solve (load, parse, deform, write) with a stand-in solve."""
    monkeypatch.setattr(rd, "solve", _fake_solve(True), raising=False)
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
