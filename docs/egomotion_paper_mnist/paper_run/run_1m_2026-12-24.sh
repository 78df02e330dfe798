#!/usr/bin/env bash
# Issue 39: SFA m=10, m=100 and egomotion to 1M pairs under the seed's protocol (the paper budget's schedule,
# snapshots at 0.5M and 1M), one after another, niced; each is stopped once its 1M snapshot is written (inside the
# run's .<name>.partial/ folder while it runs). Rerunning this script resumes an unfinished run from its checkpoint.
cd /work/main
P2V=/work/main/.venv/bin/p2v
R=/root/runs/t21
snap_of() { echo $R/.$1.partial/$1_snapshots/1000000; }
wait_for_1m() {  # name pid
  local snap=$(snap_of $1)
  while kill -0 $2 2>/dev/null; do
    if [ -f $snap/pretrain.json ] && [ -f $snap/bcnn.pt ]; then
      sleep 10; kill -TERM $2; while kill -0 $2 2>/dev/null; do sleep 2; done
      mkdir -p $R/nets; cp -r $snap $R/nets/$1_1m; cp -r $R/.$1.partial/$1_snapshots/500000 $R/nets/$1_500k
      echo "$1: stopped at 1M, snapshots copied to $R/nets" >> $R/$1.log; return
    fi
    sleep 20
  done
}
run() {  # name out-folder args...
  local name=$1 out=$2; shift 2
  [ -d $R/nets/${name}_1m ] && { echo "$name: 1M snapshot present"; return; }
  nice -n 19 $P2V egomotion pretrain --budget paper --protocol seed --mnist ../shared/data/mnist --out $out \
      --threads 2 --quiet --snapshots 0.5M,1M --seed 0 "$@" >> $R/$name.log 2>&1 &
  wait_for_1m $name $!
}
existing=$(pgrep -f "egomotion pretrain.*--out $R/sfa_m10 " | head -1)
if [ -n "$existing" ]; then wait_for_1m sfa_m10 $existing; fi
run sfa_m10 $R/sfa_m10 --method sfa --margin 10
run sfa_m100 $R/sfa_m100 --method sfa --margin 100
run egomotion $R/egomotion --method egomotion
