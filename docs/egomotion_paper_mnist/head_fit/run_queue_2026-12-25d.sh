#!/usr/bin/env bash
# Issue 39 item 3, last: scratch's second label draw at 10K labels; started after run_queue_2026-12-25c.sh.
cd /work/main
H=docs/egomotion_paper_mnist/head_fit
while pgrep -f "run_queue_2026-12-25[bc].sh" > /dev/null; do sleep 30; done
out=$H/scratch_10k_run1.txt
[ -f $out ] || .venv/bin/python bench/egomotion_fit.py --mnist ../shared/data/mnist --threads 1 --labels 10000 \
    --iterations 820,1640,3280 --run 1 > $out.partial 2>&1 && mv $out.partial $out
