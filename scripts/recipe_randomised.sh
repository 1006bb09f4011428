#!/bin/sh
# The lever log's randomised scenes (README "Competent policies: the lever log"): L18's target
# estimator refitted once more, alone, on L18's own rollouts in randomised scenes (each
# episode's table, floor and wall colours and its lights drawn from its seed:
# dwamlib.sim.scene.random_style) beside the clean demonstrations' windows, then the visual
# shifts (background, object colour, lighting) on the level-1 tasks x 20 seeds, as L18's row.
#   sh scripts/recipe_randomised.sh      # about 65 min on 2 cores; every step resumes
# Only the estimator learns: the action expert and the video stream are L18's, so the row says
# how much of the loss under a shift is the estimator's.
set -e
export MUJOCO_GL=egl HF_HUB_OFFLINE=1
R=${RUNS:-runs/levers}
INIT=${INIT:-data/levers/L18}
N=${NAME:-L18_randomised}
T=${THREADS:-2}
C=${CACHE:-$R/latent_cache_$N}
python -m dwamlib collect --tasks all --episodes 200 --out $R/hold200 --workers 2 \
    --seed-offset 50000 --hold-start 0.4
python scripts/lever.py estimator --policy $INIT --out $R/$N/estimator --rounds 1 --seeds 40 \
    --steps 4000 --hold-start 0.4 --data $R/hold200 --windows 4 --first-seed 20400 \
    --cache-dir $C --threads $T --visual-shift randomised
python scripts/lever.py visual --policy $N=$R/$N/estimator/round0/policy --trials 20 \
    --out $R/visual_$N --results results/visual_levers.json --workers $T
