#!/usr/bin/env bash
# Issue 39 item 3, continued: the heads at 100 and 300 labels (the rule's smallest budgets), SFA m=10 and m=100
# and egomotion at 1M and scratch, run 0; started after run_queue_2026-12-25b.sh. One thread.
cd /work/main
H=docs/egomotion_paper_mnist/head_fit
N=docs/egomotion_paper_mnist/nets
while pgrep -f run_queue_2026-12-25b.sh > /dev/null; do sleep 30; done
fit() {  # out args...
  local out=$H/$1.txt; shift
  [ -f $out ] && { echo "$out present"; return; }
  .venv/bin/python bench/egomotion_fit.py --mnist ../shared/data/mnist --threads 1 "$@" > $out.partial 2>&1 && mv $out.partial $out
}
for labels in 100 300; do
  fit sfa_m10_1m_${labels}_run0 --pretrained $N/sfa_m10_1m --labels $labels --iterations 50,100,200,400,800,1600 --run 0
  fit sfa_m100_1m_${labels}_run0 --pretrained $N/sfa_m100_1m --labels $labels --iterations 50,100,200,400,800,1600 --run 0
  fit egomotion_1m_${labels}_run0 --pretrained $N/egomotion_1m --labels $labels --iterations 50,100,200,400,800 --run 0
  fit scratch_${labels}_run0 --labels $labels --iterations 50,100,200,400 --run 0
done
