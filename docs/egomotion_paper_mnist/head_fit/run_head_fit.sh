#!/usr/bin/env bash
# Issue 39 item 3: how many finetuning iterations each method's head (and scratch) needs to fit its labelled
# digits, on training error only; two label draws (finetune's runs 0 and 1) at 1K and 10K labels.
# Usage: run_head_fit.sh NAME [PRETRAINED_DIR]   (no PRETRAINED_DIR: scratch). Output: head_fit/NAME.txt
cd /work/main
out=docs/egomotion_paper_mnist/head_fit/$1.txt
pre=${2:+--pretrained $2}
if [ -z "$2" ]; then counts1k=206,412,824; counts10k=820,1640,3280; else counts1k=103,206,412,824,1648; counts10k=820,1640,3280,6560; fi
for run in 0 1; do
  .venv/bin/python bench/egomotion_fit.py --mnist ../shared/data/mnist $pre --labels 1000 --iterations $counts1k --run $run --threads 1
  .venv/bin/python bench/egomotion_fit.py --mnist ../shared/data/mnist $pre --labels 10000 --iterations $counts10k --run $run --threads 1
done > $out.partial 2>&1 && mv $out.partial $out
