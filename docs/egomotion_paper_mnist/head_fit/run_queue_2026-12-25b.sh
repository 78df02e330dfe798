#!/usr/bin/env bash
# Issue 39 item 3, the head-fit measurements the 2026-12-25 session left: egomotion at 0.5M (both draws, 1K and
# 10K), scratch's 1K second draw and 10K first draw, and SFA's heads past 6,560 iterations at 10K labels (where
# 6,560 still left 1.4-3.5% training error). One thread, one job after the other; each writes its own file.
cd /work/main
H=docs/egomotion_paper_mnist/head_fit
N=docs/egomotion_paper_mnist/nets
fit() {  # out args...
  local out=$H/$1.txt; shift
  [ -f $out ] && { echo "$out present"; return; }
  .venv/bin/python bench/egomotion_fit.py --mnist ../shared/data/mnist --threads 1 "$@" > $out.partial 2>&1 && mv $out.partial $out
}
$H/run_head_fit.sh egomotion_500k $N/egomotion_500k
fit scratch_1k_run1 --labels 1000 --iterations 206,412,824 --run 1
fit sfa_m10_1m_10k_long_run0 --pretrained $N/sfa_m10_1m --labels 10000 --iterations 6560,13120,26240 --run 0
fit scratch_10k_run0 --labels 10000 --iterations 820,1640,3280 --run 0
fit sfa_m100_1m_10k_long_run0 --pretrained $N/sfa_m100_1m --labels 10000 --iterations 6560,13120,26240 --run 0
