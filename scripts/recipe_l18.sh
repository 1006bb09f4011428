#!/bin/sh
# The recipe of L18, the lever log's best policy (README "Competent policies: the lever log"):
# demonstrations that watch 0.4 s first, 2,500 Stage-3 steps from L13, then two rounds of the
# pixel estimator refitted alone on the new policy's own rollouts. About 95 min on 2 cores;
# every step resumes (collect, the estimator rounds) or is skipped once its policy exists.
# L13 (the start) shipped in data/levers/L13 until commit 51647db: `git checkout 51647db --
# data/levers/L13` restores it (float16; its float32 twin gave the numbers of the log).
set -e
export MUJOCO_GL=egl HF_HUB_OFFLINE=1
R=${RUNS:-runs/levers}
INIT=${INIT:-data/levers/L13}
python -m dwamlib collect --tasks all --episodes 200 --out $R/hold200 --workers 2 \
    --seed-offset 50000 --hold-start 0.4
[ -f $R/L15/policy/meta.json ] || python scripts/lever.py train --data $R/hold200 --init $INIT \
    --out $R/L15 --stage 3 --steps 2500 --lr 3e-4 --teacher-noise 0.1 --lambda-aux 0 \
    --keep-norm --fixed-windows --windows 4 --cache-dir $R/latent_cache
# round 0 is L17, round 1 is L18
python scripts/lever.py estimator --policy $R/L15/policy --out $R/L17 --rounds 2 --seeds 40 \
    --steps 4000 --hold-start 0.4 --data $R/hold200 --windows 4 --first-seed 20080 \
    --cache-dir $R/latent_cache
python scripts/lever.py eval --trials 20 --policy L18_240=$R/L17/round1/policy \
    --out $R/eval240 --log $R/log.jsonl
