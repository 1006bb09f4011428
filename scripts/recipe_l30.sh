#!/bin/sh
# The recipe of L30, where the lever log's action expert levels off (README "Competent policies:
# the lever log", "The action expert trained longer"; L31, L32 and L30e further are level with
# it, "Past 17,500 steps ..."): from the shipped L18, 17,500 more Stage-3 steps on the
# demonstrations that watch 0.4 s first (L19c: teacher forcing 0.1; L21: 0.02; L24, L29 and
# L30: 0.02 and a moving average of the weights), the target estimator fitted once more on
# L21's own rollouts between them (L21e), then 240 trials of L29 and of L30 at half the initial
# action noise. About 2.5 h on 2 cores with the latent cache warm (its first epoch encodes every
# window: 10 min more); every step resumes (collect, the estimator round) or is skipped once its
# policy exists.
set -e
export MUJOCO_GL=egl HF_HUB_OFFLINE=1
R=${RUNS:-runs/levers}
INIT=${INIT:-data/levers/L18}
C=${CACHE:-$R/latent_cache}
S3="--data $R/hold200 --stage 3 --lr 2e-4 --lambda-aux 0 --keep-norm --fixed-windows --windows 4"
python -m dwamlib collect --tasks all --episodes 200 --out $R/hold200 --workers 2 \
    --seed-offset 50000 --hold-start 0.4
[ -f $R/L19c/policy/meta.json ] || python scripts/lever.py train $S3 --init $INIT \
    --out $R/L19c --steps 2500 --teacher-noise 0.1 --cache-dir $C
[ -f $R/L21/policy/meta.json ] || python scripts/lever.py train $S3 --init $R/L19c/policy \
    --out $R/L21 --steps 2500 --teacher-noise 0.02 --cache-dir $C
python scripts/lever.py estimator --policy $R/L21/policy --out $R/L21e --rounds 1 --seeds 40 \
    --steps 4000 --hold-start 0.4 --data $R/hold200 --windows 4 --first-seed 20160 --cache-dir $C
[ -f $R/L24/policy/meta.json ] || python scripts/lever.py train $S3 --init $R/L21e/round0/policy \
    --out $R/L24 --steps 2500 --teacher-noise 0.02 --ema 0.999 --cache-dir $C
[ -f $R/L29/policy/meta.json ] || python scripts/lever.py train $S3 --init $R/L24/policy \
    --out $R/L29 --steps 5000 --teacher-noise 0.02 --ema 0.999 --cache-dir $C
[ -f $R/L30/policy/meta.json ] || python scripts/lever.py train $S3 --init $R/L29/policy \
    --out $R/L30 --steps 5000 --teacher-noise 0.02 --ema 0.999 --cache-dir $C
python scripts/lever.py eval --trials 20 --policy L29_n05_240=$R/L29/policy \
    --policy L30_n05_240=$R/L30/policy --sampler action_noise_scale=0.5 --out $R/eval240 \
    --log $R/log.jsonl
