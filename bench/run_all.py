"""`make bench`: every benchmark at its default (small) size, one after another.

Each script prints its own summary lines (PASS/FAIL against its target); pass
``--size paper`` to run them at the seed's full size.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

SCRIPTS = ["calibration.py", "bench_ridge.py", "bench_extraction.py", "bench_gabor.py", "bench_tuning.py", "bench_dask.py",
           "bench_egomotion.py"]
SIZED = {"bench_ridge.py", "bench_extraction.py", "bench_gabor.py", "bench_tuning.py", "bench_dask.py"}


def main(argv: list[str]) -> int:
    here = Path(__file__).parent
    failed = []
    for script in SCRIPTS:
        args = argv if script in SIZED else []
        print(f"\n==== {script} {' '.join(args)}", flush=True)
        if subprocess.run([sys.executable, str(here / script), *args]).returncode != 0:
            failed.append(script)
    print(f"\n{len(SCRIPTS) - len(failed)} of {len(SCRIPTS)} benchmark scripts ran to the end"
          + (f"; failed: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
