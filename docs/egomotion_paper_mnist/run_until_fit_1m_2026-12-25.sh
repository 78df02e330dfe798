#!/usr/bin/env bash
# Issue 39 item 4, begun: the stopping rule (--until-fit) at 1M pairs, 100 / 300 / 1K labels (10K, where SFA's heads
# need > 32x the old count, is left for a longer run), 3 runs, the same label draws and seeds as every table here.
# Job "pretrained": egomotion, SFA m=10, SFA m=100 (heads only; NETS="egomotion_500k sfa_m10_500k sfa_m100_500k"
# for the 0.5M nets); job "scratch": scratch beside (it does not depend on the nets). One thread each.
cd /work/main
R=/root/runs/t21/fit_rule
N=docs/egomotion_paper_mnist/nets
common="--mnist ../shared/data/mnist --budget quick --protocol seed --until-fit --labels 100,300,1000 --seed 0
        --compute-dtype float32 --threads 1 --quiet"
case $1 in
  pretrained)
    for net in ${NETS:-egomotion_1m sfa_m10_1m sfa_m100_1m}; do
      .venv/bin/p2v egomotion finetune --pretrained $N/$net --no-scratch $common --out $R/$net > $R/$net.log 2>&1
    done ;;
  scratch)  # finetune needs a pretrained folder; scratch's runs do not depend on it
    .venv/bin/p2v egomotion finetune --pretrained $N/egomotion_1m $common --out $R/scratch > $R/scratch.log 2>&1 ;;
esac
