#!/bin/sh
# The lever log's ablation under L18's recipe (README "Competent policies: the lever log"):
# one variant converted from L18's trained weights (stages.convert_variant: the kinematic
# module goes for static and flow_only; static's pixel estimator loses the past frames), then
# what made L18: 2,500 Stage-3 steps on the demonstrations that watch 0.4 s first, two rounds
# of the pixel estimator refitted alone on the variant's own rollouts, 240 trials.
#   sh scripts/recipe_variant.sh static      # about 70 min on 2 cores; every step resumes
# The variant gets all of L18's training and its own on top: the ablation compares inputs,
# and a budget difference, if any, favours the variant.
set -e
V=${1:?usage: sh scripts/recipe_variant.sh static|flow_only|kinematic_only}
export MUJOCO_GL=egl HF_HUB_OFFLINE=1
R=${RUNS:-runs/levers}
INIT=${INIT:-data/levers/L18}
python -m dwamlib collect --tasks all --episodes 200 --out $R/hold200 --workers 2 \
    --seed-offset 50000 --hold-start 0.4
[ -f $R/$V/stage3/policy/meta.json ] || python scripts/lever.py train --data $R/hold200 \
    --init $INIT --variant $V --out $R/$V/stage3 --stage 3 --steps 2500 --lr 3e-4 \
    --teacher-noise 0.1 --lambda-aux 0 --keep-norm --fixed-windows --windows 4 \
    --cache-dir $R/latent_cache
python scripts/lever.py estimator --policy $R/$V/stage3/policy --out $R/$V/estimator \
    --rounds 2 --seeds 40 --steps 4000 --hold-start 0.4 --data $R/hold200 --windows 4 \
    --first-seed 20080 --cache-dir $R/latent_cache
python scripts/lever.py eval --trials 20 --policy ${V}_240=$R/$V/estimator/round1/policy \
    --out $R/eval240_$V --log $R/log.jsonl
