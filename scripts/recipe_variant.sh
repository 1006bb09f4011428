#!/bin/sh
# The lever log's ablation under L18's recipe (README "Competent policies: the lever log"):
# one variant converted from L18's trained weights (stages.convert_variant: the kinematic
# module goes for static and flow_only; static's pixel estimator loses the past head frames,
# which flow_only and kinematic_only keep: the history every variant but static has), then what
# made L18: 2,500 Stage-3 steps on the demonstrations that watch 0.4 s first, two rounds
# of the pixel estimator refitted alone on the variant's own rollouts, 240 trials.
#   sh scripts/recipe_variant.sh static      # about 70 min on 2 cores; every step resumes
#   THREADS=1 sh scripts/recipe_variant.sh flow_only &  # two variants side by side, one core
#   THREADS=1 sh scripts/recipe_variant.sh kinematic_only &  # each (after the collection)
#   PAST=0 sh scripts/recipe_variant.sh full  # full_nopast: the estimator without past frames
#   sh scripts/recipe_variant.sh rgb_history  # the RGB control: past frames in place of flow
# The variant gets all of L18's training and its own on top: the ablation compares inputs,
# and a budget difference, if any, favours the variant.
set -e
V=${1:?usage: sh scripts/recipe_variant.sh static|flow_only|kinematic_only|full|rgb_history}
N=$V; X=""
if [ "${PAST:-1}" = 0 ]; then N=${V}_nopast; X=--no-past; fi  # motion via flow and tokens only
export MUJOCO_GL=egl HF_HUB_OFFLINE=1
R=${RUNS:-runs/levers}
INIT=${INIT:-data/levers/L18}
T=${THREADS:-2}                 # torch threads (and evaluation workers) of this run
C=${CACHE:-$R/latent_cache_$N}  # one cache per run: two runs never write the same file
python -m dwamlib collect --tasks all --episodes 200 --out $R/hold200 --workers 2 \
    --seed-offset 50000 --hold-start 0.4
[ -f $R/$N/stage3/policy/meta.json ] || python scripts/lever.py train --data $R/hold200 \
    --init $INIT --variant $V $X --out $R/$N/stage3 --stage 3 --steps 2500 --lr 3e-4 \
    --teacher-noise 0.1 --lambda-aux 0 --keep-norm --fixed-windows --windows 4 \
    --cache-dir $C --threads $T
python scripts/lever.py estimator --policy $R/$N/stage3/policy --out $R/$N/estimator \
    --rounds 2 --seeds 40 --steps 4000 --hold-start 0.4 --data $R/hold200 --windows 4 \
    --first-seed 20080 --cache-dir $C --threads $T
python scripts/lever.py eval --trials 20 --policy ${N}_240=$R/$N/estimator/round1/policy \
    --out $R/eval240_$N --log $R/log.jsonl --workers $T
