"""`python -m benchmarks run` runs and writes its result files (a smoke test: no timing is
asserted). The smallest configuration (`--smoke`) keeps it within about a minute on 2 cores."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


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
