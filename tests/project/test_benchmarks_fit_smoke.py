"""The fitting benchmark's scenes and runner on the smallest configuration (the decimated
knight, 500 scan points): the scenes are what they claim, a method plugs in as one entry,
and `python -m benchmarks.suite_fit --smoke` writes its result files. No timing is
asserted. Skipped without the shared meshes or libigl."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from benchmarks import _common as C, suite_fit

REPO = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.skipif(
    not (C.MESH_DIR / "decimated-knight.off").is_file(),
    reason=f"the shared meshes are not under {C.MESH_DIR}",
)


@pytest.fixture(scope="module")
def scenes():
    pytest.importorskip("igl")
    return suite_fit.make_scenes(C.Context(quick=True, smoke=True))


def test_scenes(scenes):
    import igl

    assert [s.name.split(": ")[1] for s in scenes] == [
        "pose + noise", "partial + outliers", "large motion + landmarks"]
    for s in scenes:
        assert s.truth.shape == s.vertices.shape and s.faces.shape[1] == 3
        assert s.target_points.shape == s.target_normals.shape
        np.testing.assert_allclose(np.linalg.norm(s.target_normals, axis=1), 1.0, rtol=1e-12)
        # the scan's inliers lie on the posed surface, within the noise (0.25% of the diagonal)
        inliers = s.target_points[: len(s.target_points) - s.outliers]
        sq = igl.point_mesh_squared_distance(inliers, s.truth, s.faces.astype(np.int64))[0]
        assert np.sqrt(np.mean(sq)) < 0.0025 * s.diagonal * 1.2
        # the pose moved the mesh
        assert suite_fit.vertex_error_pct(s, s.vertices)[0] > 1.0
        assert suite_fit.vertex_error_pct(s, s.truth) == (0.0, 0.0)
    partial = scenes[1]
    assert partial.outliers == (len(partial.target_points) - partial.outliers) // 10
    assert np.all(partial.target_normals[: -partial.outliers, 2] > 0)  # one side only
    big = scenes[2]
    np.testing.assert_array_equal(big.landmark_targets, big.truth[big.landmarks])
    assert len(set(big.landmarks.tolist())) == len(big.landmarks)


def test_arap_pose_meets_its_handles():
    pytest.importorskip("igl")
    from reddeform_jax._io.mesh import load_mesh

    m = load_mesh(C.MESH_DIR / "decimated-knight.off")
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    pose = suite_fit.arap_pose(v, f, 0.1, 45.0, 0.2)
    s = C.make_scene("x", v, f, fraction=0.1, angle_deg=45.0, shift=0.2)
    np.testing.assert_allclose(pose[s.handle_indices], s.targets, atol=1e-9 * s.extent)


def test_farthest_points_against_brute_force():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(200, 3))
    idx = suite_fit.farthest_points(p, 8)
    for i in range(1, 8):
        d = np.min(np.linalg.norm(p[:, None] - p[idx[:i]][None], axis=-1), axis=1)
        assert d[idx[i]] == d.max()


def test_a_method_plugs_in(scenes, monkeypatch):
    """A candidate is one dict entry; it gets rows, ratios and the two targets per scene."""
    monkeypatch.setattr(suite_fit, "make_scenes", lambda ctx: scenes[:1])
    methods = {suite_fit.SUMNER: suite_fit.nricp_sumner, "the truth": lambda s: s.truth}
    rows, targets, notes = suite_fit.run(C.Context(quick=True, smoke=True), methods=methods)
    assert [r["method"] for r in rows] == [suite_fit.REST, suite_fit.SUMNER, "the truth"]
    truth = rows[2]
    assert truth["mean_error_pct"] == 0.0 and truth["error_ratio_vs_sumner"] == 0.0
    assert rows[1]["mean_error_pct"] < rows[0]["mean_error_pct"]  # the baseline fits
    assert [t["met"] for t in targets] == [True, True] and notes


@pytest.mark.slow
def test_suite_runs_alone_and_writes_results(tmp_path):
    pytest.importorskip("igl")  # the scenes are posed by libigl ARAP
    out = tmp_path / "results"
    env = {**os.environ, "MPLBACKEND": "Agg", "PYTHONPATH": str(REPO)}
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks.suite_fit", "--smoke", "--no-plots", "--out",
         str(out)], cwd=REPO, env=env, capture_output=True, text=True, timeout=240,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    doc = json.loads((out / "fit.json").read_text())
    assert doc["suite"] == "fit" and doc["quick"] is True
    methods = {r["method"] for r in doc["rows"]}
    assert {suite_fit.REST, *suite_fit.METHODS} <= methods
    assert all(r["mean_error_pct"] is not None for r in doc["rows"])
    assert (out / "fit.md").read_text().startswith("# ")
