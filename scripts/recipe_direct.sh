#!/bin/sh
# The lever log's direct path (README "Competent policies: the lever log"): L18 gains an MLP
# from the robot state, the target token's reading and the instruction to the mean chunk
# (stages.add_direct_path; the flow then models the actions' residual around it), then L18's
# Stage-3 recipe: 2,500 steps on the demonstrations that watch 0.4 s first, teacher forcing
# 0.1, the estimator kept as L18's (lambda_aux 0). Then the action expert with the whole truth
# in its token on the lever protocol (L15 / L17 / L18's share one action expert: 44 / 60) and
# the 240 trials with its own estimate.
#   sh scripts/recipe_direct.sh      # about 65 min on 2 cores; every step resumes
#   FIT=4000 NAME=direct_fit CACHE=runs/levers/latent_cache_direct sh scripts/recipe_direct.sh
#     # the direct path fitted alone first (4,000 steps of 256 windows with the true target, as
#     # the privileged references are) and kept fixed while the flow learns its residual
set -e
export MUJOCO_GL=egl HF_HUB_OFFLINE=1
R=${RUNS:-runs/levers}
INIT=${INIT:-data/levers/L18}
N=${NAME:-direct}
W=${WIDTH:-512}                 # the direct path's width
F=${FIT:-0}                     # steps of fitting it alone first (0: it trains with the rest)
T=${THREADS:-2}
C=${CACHE:-$R/latent_cache_$N}
python -m dwamlib collect --tasks all --episodes 200 --out $R/hold200 --workers 2 \
    --seed-offset 50000 --hold-start 0.4
[ -f $R/$N/stage3/policy/meta.json ] || python scripts/lever.py train --data $R/hold200 \
    --init $INIT --out $R/$N/stage3 --stage 3 --steps 2500 --lr 3e-4 --teacher-noise 0.1 \
    --lambda-aux 0 --keep-norm --fixed-windows --windows 4 --cache-dir $C --threads $T \
    --direct-path $W --direct-fit $F
grep -q "\"$N\":" results/target_token.json || python scripts/lever.py token \
    --policy $N=$R/$N/stage3/policy --noises 0 --threads $T --out results/target_token.json
python scripts/lever.py eval --trials 20 --policy ${N}_240=$R/$N/stage3/policy \
    --out $R/eval240_$N --log $R/log.jsonl --workers $T
