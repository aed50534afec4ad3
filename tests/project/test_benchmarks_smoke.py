"""`python -m benchmarks run` runs and writes its result files (a smoke test: no timing is
asserted). The smallest configuration (`--smoke`) keeps it within about a minute on 2 cores."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_benchmarks_run_writes_results(tmp_path):
    out = tmp_path / "results"
    env = {**os.environ, "MPLBACKEND": "Agg", "PYTHONPATH": str(REPO)}
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks", "run", "--smoke", "--no-plots",
         "--suite", "libigl,scipy,scaling", "--out", str(out)],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=240,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    for suite in ("libigl", "scipy", "scaling"):
        doc = json.loads((out / f"{suite}.json").read_text())
        assert doc["suite"] == suite and doc["quick"] is True
        assert {"cpu_model", "cores", "jax", "jaxlib", "device"} <= set(doc["machine"])
        assert isinstance(doc["rows"], list) and isinstance(doc["targets"], list)
        assert (out / f"{suite}.md").read_text().startswith("# ")
    assert (out / "targets.md").is_file()


def test_timed_solves_pay_their_set_up(monkeypatch):
    """`without_setup_cache` empties the set-up cache of set-ups before each call, so a
    timed `rd.solve` builds its set-up every time; term counts per shape stay cached."""
    import numpy as np

    import reddeform_jax as rd
    from benchmarks import _common as C
    from reddeform_jax._solvers import solve as _solve

    cache = _solve.SetupCache(maxsize=8)
    monkeypatch.setattr(_solve, "SETUP_CACHE", cache)
    monkeypatch.setattr("reddeform_jax.internal.SETUP_CACHE", cache)
    builds = []
    make = _solve._prepare
    monkeypatch.setattr(_solve, "_prepare", lambda *a: builds.append(1) or make(*a))
    pts = np.random.default_rng(0).uniform(size=(200, 3)) * [1.0, 4.0, 1.0]
    model = rd.ReducedModel.from_points(pts, num_nodes=12, seed=0)
    src = pts[:8]
    rd.prepare(model, src)
    rd.prepare(model, src)
    assert len(builds) == 1  # the cache answers the same content
    timed = C.without_setup_cache(lambda: rd.prepare(model, src))
    timed()
    timed()
    assert len(builds) == 3
    assert [k[0] for k in cache._entries] == ["num_terms", "prepare"]


@pytest.mark.parametrize(
    "ratio, goal, text",
    [(0.10002, 0.1, "0.10002"), (0.0999996, 0.1, "0.0999996"), (0.1, 0.1, "0.1"),
     (0.0832, 0.1, "0.0832"), (1.995, 2.0, "1.995"), (1.9949, 2.0, "1.99")],
)  # fmt: skip
def test_a_ratio_that_misses_its_goal_is_never_printed_as_the_goal(ratio, goal, text):
    from benchmarks._common import fmt_ratio

    assert fmt_ratio(ratio, goal) == text
