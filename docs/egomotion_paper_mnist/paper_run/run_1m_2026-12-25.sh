#!/usr/bin/env bash
# Issue 39, continued on 2026-12-25 (a new machine: /root/runs/t21 of 2026-12-24 was lost with the old one; SFA
# m=10's nets were already committed). SFA m=100 to 1M (snapshots 0.5M, 1M) and, beside it, egomotion to 1M with snapshots
# every 0.25M for the scaling law, both under the seed's protocol and the paper budget's schedule, niced; each
# stopped once its 1M snapshot is written, all its snapshots copied to $R/nets/<name>_<pairs>. Rerunning this
# script resumes an unfinished run from its checkpoint. One thread each: beside the session's other jobs (load 4-7
# on 2 cores) the 2-thread run got 17-45 pairs/s, its threads waiting on each other (bench, alone: 1,310).
cd /work/main
P2V=/work/main/.venv/bin/p2v
R=/root/runs/t21
NETS=/work/main/docs/egomotion_paper_mnist/nets
snaps() { echo $R/.$1.partial/$1_snapshots; }
wait_for_1m() {  # name pid
  while kill -0 $2 2>/dev/null; do
    if [ -f $(snaps $1)/1000000/pretrain.json ] && [ -f $(snaps $1)/1000000/bcnn.pt ]; then
      sleep 10; kill -TERM $2; while kill -0 $2 2>/dev/null; do sleep 2; done
      mkdir -p $R/nets; for d in $(snaps $1)/*/; do cp -r $d $R/nets/$1_$(basename $d); done
      echo "$1: stopped at 1M, snapshots copied to $R/nets" >> $R/$1.log; return
    fi
    sleep 20
  done
}
run() {  # name out-folder snapshots args...
  local name=$1 out=$2 snapshots=$3; shift 3
  [ -d $R/nets/${name}_1000000 ] && { echo "$name: 1M snapshot present"; return; }
  [ -d $NETS/${name}_1m ] && { echo "$name: 1M snapshot committed in $NETS"; return; }
  local existing=$(pgrep -f "egomotion pretrain.*--out $out " | head -1)
  if [ -z "$existing" ]; then
    nice -n 19 $P2V egomotion pretrain --budget paper --protocol seed --mnist ../shared/data/mnist --out $out \
        --threads 1 --quiet --snapshots $snapshots --seed 0 "$@" >> $R/$name.log 2>&1 &
    existing=$!
  fi
  wait_for_1m $name $existing
}
# side by side, one core each
run sfa_m100 $R/sfa_m100 0.5M,1M --method sfa --margin 100 &
run egomotion $R/egomotion 0.25M,0.5M,0.75M,1M --method egomotion &
wait
