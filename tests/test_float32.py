"""float32 works end to end; its accuracy against float64 is what the README states."""

import json
import subprocess
import sys
import textwrap

import numpy as np

import reddeform_jax as rd
from reddeform_jax._demo import bar_scene

SCRIPT = textwrap.dedent(
    """
    import json, sys, warnings
    import numpy as np
    warnings.simplefilter("error")  # no dtype warnings may leak to a float32 user
    import reddeform_jax as rd
    from reddeform_jax._demo import bar_scene
    s = bar_scene(num_nodes=20)
    pts = np.asarray(s.mesh.vertices, dtype=np.float32)
    model = rd.ReducedModel.from_points(pts, num_nodes=20, k_support=6)
    sol = rd.solve(model, pts[s.handle_indices], np.asarray(s.targets, np.float32))
    d = rd.deform(model, sol.transforms, pts)
    json.dump({"dtype": str(d.dtype), "converged": bool(sol.converged),
               "energy": float(sol.energy), "points": np.asarray(d).tolist()}, sys.stdout)
    """
)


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
    model = rd.ReducedModel.from_points(pts, num_nodes=20, k_support=6)
    sol = rd.solve(model, pts[s.handle_indices], s.targets)
    ref = np.asarray(rd.deform(model, sol.transforms, pts))
    diag = np.linalg.norm(np.ptp(pts, axis=0))
    # Stated accuracy of float32: energy to 1e-4 relative, positions to 1e-2 of the diagonal
    # (the soft bending modes are resolved only to sqrt(eps) of the stiff handle term).
    np.testing.assert_allclose(f32["energy"], float(sol.energy), rtol=1e-4)
    assert np.abs(np.asarray(f32["points"]) - ref).max() <= 1e-2 * diag
