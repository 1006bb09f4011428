#!/bin/sh
# The motion sweep on the competent policies (README "Competent policies: the lever log"): L18
# under one motion setting of the paper's sensitivity study (history length K2 / K8, stride
# D2 / D8, rendering scale p95 or fixed; pipeline.sweep_settings): hold200's history flow recomputed
# under the setting (lever.py derive: the episodes linked), then L18's recipe on it as for a
# variant (scripts/recipe_variant.sh): 2,500 Stage-3 steps with L18's normalisation and the
# derived data's descriptor statistics (train --keep-norm adopts the data's motion setting),
# two rounds of the pixel estimator refitted on the policy's own rollouts, 240 trials.
#   sh scripts/recipe_sweep.sh K8     # about 2 h 20 min on 2 cores, 2 h with hold200 already
#                                     # collected; resumes (all six measured)
# K2 and K8 change the model's input (another number of flow frames, kinematic tokens and past
# head frames): train --keep-norm converts L18's weights (stages.convert_history: the newest
# intervals keep theirs; K8's older frames start at zero weight in the estimator).
set -e
S=${1:?usage: sh scripts/recipe_sweep.sh K2|K8|D2|D8|p95|fixed}
N=sweep_$S
export MUJOCO_GL=egl HF_HUB_OFFLINE=1
R=${RUNS:-runs/levers}
INIT=${INIT:-data/levers/L18}
T=${THREADS:-2}                 # torch threads (and evaluation workers) of this run
C=${CACHE:-$R/latent_cache_$N}  # one cache per run: two runs never write the same file
D=$R/hold200_$S
python -m dwamlib collect --tasks all --episodes 200 --out $R/hold200 --workers 2 \
    --seed-offset 50000 --hold-start 0.4
python scripts/lever.py derive --data $R/hold200 --setting $S --out $D --workers 2
[ -f $R/$N/stage3/policy/meta.json ] || python scripts/lever.py train --data $D \
    --init $INIT --out $R/$N/stage3 --stage 3 --steps 2500 --lr 3e-4 \
    --teacher-noise 0.1 --lambda-aux 0 --keep-norm --fixed-windows --windows 4 \
    --cache-dir $C --threads $T
python scripts/lever.py estimator --policy $R/$N/stage3/policy --out $R/$N/estimator \
    --rounds 2 --seeds 40 --steps 4000 --hold-start 0.4 --data $D --windows 4 \
    --first-seed 20080 --cache-dir $C --threads $T
python scripts/lever.py eval --trials 20 --policy ${N}_240=$R/$N/estimator/round1/policy \
    --out $R/eval240_$N --log $R/log.jsonl --workers $T
