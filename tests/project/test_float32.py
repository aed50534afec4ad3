"""float32 works end to end; its accuracy against float64 is what the README states."""

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from helpers import lifted_bar_points

import reddeform_jax as rd
from reddeform_jax._app.demo import bar_scene

SCRIPT = textwrap.dedent(
    """
    import json, sys, warnings
    import numpy as np
    warnings.simplefilter("error")  # no dtype warnings may leak to a float32 user
    import reddeform_jax as rd
    from reddeform_jax._app.demo import bar_scene
    s = bar_scene(num_nodes=20)
    pts = np.asarray(s.mesh.vertices, dtype=np.float32)
    model = rd.ReducedModel.from_points(pts, num_nodes=20)  # K derived
    sol = rd.solve(model, pts[s.handle_indices], np.asarray(s.targets, np.float32))
    d = rd.deform(model, sol.transforms, pts)
    json.dump({"dtype": str(d.dtype), "converged": bool(sol.converged),
               "energy": float(sol.energy), "points": np.asarray(d).tolist()}, sys.stdout)
    """
)


@pytest.mark.slow
def test_float32_solve_matches_float64():
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=300,
        env={"JAX_ENABLE_X64": "0", "PATH": "", "MPLBACKEND": "Agg"},
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    f32 = json.loads(out.stdout)
    assert f32["dtype"] == "float32" and f32["converged"]

    s = bar_scene(num_nodes=20)
    pts = np.asarray(s.mesh.vertices, dtype=np.float64)
    model = rd.ReducedModel.from_points(pts, num_nodes=20)  # K derived
    sol = rd.solve(model, pts[s.handle_indices], s.targets)
    ref = np.asarray(rd.deform(model, sol.transforms, pts))
    diag = np.linalg.norm(np.ptp(pts, axis=0))
    # Stated accuracy of float32: energy to 1e-4 relative, positions to 1e-2 of the diagonal
    # (the soft bending modes are resolved only to sqrt(eps) of the stiff handle term).
    np.testing.assert_allclose(f32["energy"], float(sol.energy), rtol=1e-4)
    assert np.abs(np.asarray(f32["points"]) - ref).max() <= 1e-2 * diag


@pytest.mark.slow
def test_float32_far_from_the_origin_is_as_accurate_as_its_coordinates():
    # The blend is written about the node centroid, so a shape at 1e6 deforms to within
    # about an ulp of its coordinates (0.0625 there) instead of several.

    pts, ends, targets = lifted_bar_points()
    near = rd.ReducedModel.from_points(pts.astype(np.float32), 20)
    ref = rd.deform(near, rd.solve(near, pts[ends], targets).transforms, pts.astype(np.float32))
    offset = np.array([1e6, -1e6, 1e6])
    far_pts = (pts + offset).astype(np.float32)
    with pytest.warns(rd.PrecisionWarning, match="resolve only"):
        far = rd.ReducedModel.from_points(far_pts, 20)
    sol = rd.solve(far, (pts[ends] + offset), targets + offset)
    out = np.asarray(rd.deform(far, sol.transforms, far_pts), np.float64) - offset
    assert bool(sol.converged)
    assert np.abs(out - np.asarray(ref)).max() <= 1.0 * np.spacing(np.float32(1e6))


def test_float32_near_the_origin_does_not_warn():
    pts = np.random.default_rng(0).normal(size=(200, 3)).astype(np.float32) + 100.0
    rd.ReducedModel.from_points(pts, 10)  # warnings are errors in this suite
