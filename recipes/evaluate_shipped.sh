#!/usr/bin/env bash
# The shipped model's test tables (MODEL_CARD.md), after recipes/shipped.sh made the data:
# the held-back meshes at 10k and 25k points (clean, low and medium noise), at 100k points
# (all six categories), with 20 far stray points per 100k cloud, and furnished rooms; the
# model beside the previous release (bbox-v1), PCA and jet (each at the one k of the sweep
# that minimises its Average on the split). COMPARE="DIR ..." names the other models
# (default jaxnormals/weights/bbox-v1; COMPARE= for none).
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${DATA:-data}
OUT=${OUT:-results/test}
K=10,18,32,64,112,256
for d in m10k m25k; do
    (cat $DATA/$d/testset_no_noise.txt $DATA/$d/testset_low_noise.txt \
         $DATA/$d/testset_med_noise.txt) > $DATA/$d/testset_clean_low_med.txt
done
# COMPARE: other models evaluated beside the shipped one (COMPARE= for none).
COMPARE=${COMPARE-jaxnormals/weights/bbox-v1}
others=()
for c in $COMPARE; do others+=(--ckpt "$c"); done
ev() { python evaluate.py --ckpt default "${others[@]}" --k-sweep $K \
           --no-plots --no-progress "$@"; }
ev --data $DATA/m100k --out $OUT/100k
ev --data $DATA/m100k-strays --out $OUT/100k-strays
ev --data $DATA/m10k --testset testset_clean_low_med.txt --out $OUT/10k
ev --data $DATA/m25k --testset testset_clean_low_med.txt --out $OUT/25k
ev --data $DATA/scenes-test --out $OUT/scenes
