"""A killed fit leaves nothing that looks finished; results do not depend on the thread count."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from encoding.base.tsv import read_tsv

P2V = [sys.executable, "-m", "p2v.cli"]


# Runs `p2v fit` with a pause at one point of writing the fit directory, announced on stdout.
PAUSED_FIT = textwrap.dedent(
    """
    import os, sys, time
    import encoding.base.atomic, p2v.fit.pipeline
    from p2v.cli import main

    where = sys.argv[1]

    def pause(what):
        print("PAUSED", what, flush=True)
        time.sleep(120)  # killed here

    if where == "inside":  # voxels.tsv is written, fit.json not yet
        write_tsv = p2v.fit.pipeline.write_tsv

        def write_then_pause(path, table):
            write_tsv(path, table)
            pause(path)

        p2v.fit.pipeline.write_tsv = write_then_pause
    else:  # every file is written; the rename that publishes them has not run
        replace = os.replace

        def pause_then_replace(src, dst):
            pause(dst)
            replace(src, dst)

        encoding.base.atomic.os.replace = pause_then_replace
    sys.exit(main(sys.argv[2:]))
    """
)


@pytest.mark.parametrize("where", ["inside", "rename"])
def test_killed_fit_leaves_no_fit_directory(tiny_job, tmp_path, where):
    """SIGKILL while the fit directory is being written: in the writer, and just before the rename."""
    out = tmp_path / "FIT"
    args = ["fit", "--study", str(tiny_job.study), "--features", str(tiny_job.categories), "--out", str(out)]
    proc = subprocess.Popen([sys.executable, "-c", PAUSED_FIT, where, *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, cwd=tmp_path)
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if line.startswith("PAUSED"):
            break
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert any(line.startswith("PAUSED") for line in lines), "".join(lines)  # killed mid-write, not before
    assert proc.returncode == -signal.SIGKILL
    assert not out.exists()
    partial = [p for p in tmp_path.iterdir() if p.name.startswith(".FIT.tmp-")]
    assert len(partial) == 1 and (partial[0] / "voxels.tsv").is_file()  # the write had begun
    assert all(p.name.startswith(".") for p in tmp_path.iterdir())  # nothing that looks finished
    # The next run cleans up and finishes.
    done = subprocess.run(P2V + args, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["FIT"]


def test_thread_count_changes_results_only_within_tolerance(tiny_job, tmp_path):
    """README: across thread counts, test r agrees within 1e-5 and the chosen alphas are identical."""
    tables = []
    for threads in ("1", "2"):
        out = tmp_path / f"FIT{threads}"
        env = {**os.environ, "OMP_NUM_THREADS": threads, "MKL_NUM_THREADS": threads}
        done = subprocess.run(P2V + ["fit", "--study", str(tiny_job.study), "--features", str(tiny_job.alexnet),
                                     "--spaces", "conv5,fc6,fc7", "--out", str(out)], env=env,
                              capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
        tables.append(read_tsv(out / "voxels.tsv"))
    one, two = tables
    # README's documented agreement, not a derived bound: 1 and 2 threads split float32 reductions over up
    # to p = 43,264 features differently (~sqrt(p) u ~ 1e-5 relative per sum in practice, averaged over the
    # test images in r); a worst-case bound from the solve's conditioning exceeds 1e-2. Exact agreement
    # would need thread-count-invariant reductions in the source.
    for space in ("conv5", "fc6", "fc7"):
        np.testing.assert_allclose(one[f"test_r__{space}"], two[f"test_r__{space}"], rtol=0, atol=1e-5, equal_nan=True)
    np.testing.assert_array_equal(one["alpha"], two["alpha"])
