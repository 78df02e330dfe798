"""The page's size and build time for a demo directory (``p2v demo --out DIR``): best of several builds.

    python bench/bench_page.py demo_out [--repeats 3]

Prints the CPU, the page's size in MB (and what its embedded images and the nilearn viewers take), the
best and the median build time (and the best CPU time, which a loaded machine inflates less) of
``encoding.page.analysis_page.write_page`` in this process (imports warm: what
``p2v demo`` and ``p2v sweep`` pay), and the first build's time, which pays the imports (torch through
``p2v info``'s facts, matplotlib) as a fresh ``p2v page`` does. PASS when the page is under 5 MB.
"""
from __future__ import annotations

import argparse
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path

LIMIT_MB = 5.0


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("demo", type=Path, help="a p2v demo output directory")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    from encoding.base.hardware import capabilities

    started = time.perf_counter()
    from encoding.page.analysis_page import write_page

    d = args.demo
    kwargs = dict(fits=[d / "fit_convnet", d / "fit_baseline"], labels=["ConvNet", "Baseline"], report=d / "report",
                  figures=[d / "figures"], tuning=[d / "tuning"] if (d / "tuning").is_dir() else [], force=True,
                  verbose=False)
    times, cpu = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            result = write_page(out=Path(tmp) / "page", **kwargs)
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
            if k == 0:
                first = time.perf_counter() - started
        text = result.path.read_text()
    images = sum(len(m) for m in re.findall(r"data:image/png;base64,[A-Za-z0-9+/=]+", text))
    viewers = sum(len(m) for m in re.findall(r'<iframe class="viewer".*?</iframe>', text, re.S))
    mb = result.n_bytes / 1e6
    print(f"CPU: {capabilities('cpu').name}")
    print(f"page: {mb:.2f} MB ({images / 1e6:.2f} MB embedded PNGs, {viewers / 1e6:.2f} MB nilearn viewers), "
          f"{len(re.findall('<img ', text))} images")
    print(f"build: best {min(times):.2f} s, median {statistics.median(times):.2f} s of {len(times)} "
          f"(imports warm), best CPU time {min(cpu):.2f} s; first build with the imports {first:.2f} s")
    print(f"{'PASS' if mb < LIMIT_MB else 'FAIL'}: page {mb:.2f} MB (limit {LIMIT_MB:g} MB)")
    return 0 if mb < LIMIT_MB else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
