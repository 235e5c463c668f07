#!/usr/bin/env bash
# bbox-v1 (the weights in jaxnormals/weights/bbox-v1), stages 1-8 of the bbox lineage, from a
# clean clone, in one command:
#
#     bash recipes/bbox-v1.sh     # writes BBOX_EXPORT (default runs/bbox-v1-export)
#
# The commands, flags, epochs, learning rates and lists of MODEL_CARD.md ("The previous
# release: bbox-v1"), with the merges done by `datasets merge` (renamed draws, repeated list
# entries) instead of symlinks and list surgery. Resumable like recipes/shipped.sh: a dataset
# with its completion marker and a run with its `finished` file are skipped, an interrupted
# run continues with --resume; the export (seconds) is rewritten each time. It never writes
# under jaxnormals/weights/ unless BBOX_EXPORT says so. SMOKE=1 runs every step on tiny data
# for 1 epoch (recipes/smoke.sh), to prove the command chain.
set -euo pipefail
cd "$(dirname "$0")/.."
D="python -m jaxnormals.datasets"
TRAIN_SET=()  # overrides after each stage's own (recipes/smoke.sh's)
[ -z "${SMOKE:-}" ] || source recipes/smoke.sh
MESHES=${MESHES:-../shared/meshes/train}
DATA=${DATA:-data}
RUNS=${RUNS:-runs}
BBOX_EXPORT=${BBOX_EXPORT:-$RUNS/bbox-v1-export}

done_dataset() { [ -f "$1/.jaxnormals-dataset.json" ]; }

# 1. Datasets. The meshes are split as they were then (before the 19 meshes added later):
#    of the first 14 meshes of ../shared/meshes/SOURCES.md, 9 train, spot and abc8_00000007
#    validate, armadillo, featuretype and rocker_arm are held back; the other 19 are left out.
#    Every draw converts all 14 (not only the training ones): a mesh's random stream is its
#    position among the converted meshes, so the clouds are those of the original draws.
SPLIT=(--train abc4_00000008 blub_fish bunny cheburashka fandisk homer horse idler_riser
       plate_holes --validation spot abc8_00000007 --test armadillo featuretype rocker_arm)
done_dataset $DATA/builtin || $D builtin --out $DATA/builtin
for seed in 0 1 2 3; do  # data/meshes (seed 0) and the later draws data/meshes-s1, -s2, -s3
    out=$DATA/meshes$([ $seed = 0 ] || echo -s$seed)
    done_dataset $out || $D meshes --meshes $MESHES --out $out --seed $seed "${SPLIT[@]}"
done
# data/merged: the built-in shapes and the meshes (68 training clouds; stages 1-2), and
# trainingset_meshx2.txt (stage 3: the 36 mesh clouds twice, 104 entries).
done_dataset $DATA/merged || $D merge --out $DATA/merged $DATA/builtin $DATA/meshes \
    --train-list trainingset_meshx2.txt --repeat $DATA/meshes=2
# data/merged2 (stages 4-6): + the seed-1 draw as *_s1 (training clouds only), the
# medium-noise clouds listed twice: trainingset_mesh2med.txt, 130 entries.
done_dataset $DATA/merged2 || $D merge --out $DATA/merged2 $DATA/merged $DATA/meshes-s1 \
    --suffix $DATA/meshes-s1=_s1 --train-only $DATA/meshes-s1 \
    --train-list trainingset_mesh2med.txt \
    --repeat $DATA/merged:5.00e-02=2 --repeat $DATA/meshes-s1:5.00e-02=2
# data/merged4 (stage 7): stage 4's list + the seed-2 draw as *_s2: trainingset_mesh3.txt, 166.
done_dataset $DATA/merged4 || $D merge --out $DATA/merged4 $DATA/merged2 $DATA/meshes-s2 \
    --suffix $DATA/meshes-s2=_s2 --train-only $DATA/meshes-s2 \
    --train-from $DATA/merged2=trainingset_mesh2med.txt --train-list trainingset_mesh3.txt
# data/merged5 (stage 8): stage 7's list + the seed-3 draw as *_s3, its medium-noise clouds
# twice: trainingset_mesh4.txt, 211 entries.
done_dataset $DATA/merged5 || $D merge --out $DATA/merged5 $DATA/merged4 $DATA/meshes-s3 \
    --suffix $DATA/meshes-s3=_s3 --train-only $DATA/meshes-s3 \
    --train-from $DATA/merged4=trainingset_mesh3.txt --train-list trainingset_mesh4.txt \
    --repeat $DATA/meshes-s3:5.00e-02=2

# 2. Training (configs/cpu.py, train.py's default preset).
train() {  # train RUN ARGS...: runs, resumes, or skips a finished run
    local run=$1; shift
    if [ -f "$RUNS/$run/finished" ]; then return; fi
    local resume=()
    [ -d "$RUNS/$run/checkpoints/last" ] && resume=(--resume)
    python train.py --workdir "$RUNS/$run" "${resume[@]}" "$@" "${TRAIN_SET[@]}"
    touch "$RUNS/$run/finished"
}
# stage 1: single scales 0.03 (12 epochs) and 0.05 (6 epochs), then the multi-scale model
train cpu-0.03 --scales 0.03 --data $DATA/merged
train cpu-0.05 --scales 0.05 --data $DATA/merged --set train.epochs=6
train cpu-ms --scales 0.03,0.05 --data $DATA/merged --init-from $RUNS/cpu-0.03,$RUNS/cpu-0.05 \
    --set train.epochs=2 --set train.learning_rate=3e-4
# stage 3: fine-tune stage 2, the mesh clouds twice
train cpu-ms-ft --scales 0.03,0.05 --data $DATA/merged --init-from $RUNS/cpu-ms \
    --set data.train_list=trainingset_meshx2.txt \
    --set train.epochs=14 --set train.learning_rate=3e-4
# stage 4: fine-tune stage 3 with the seed-1 draw, medium noise twice
train cpu-ms-ft2 --scales 0.03,0.05 --data $DATA/merged2 --init-from $RUNS/cpu-ms-ft \
    --set data.train_list=trainingset_mesh2med.txt \
    --set train.epochs=24 --set train.learning_rate=3e-4
# stage 5: fine-tune stage 4 at radii 0.03 + 0.04
train cpu-ms-ft4 --scales 0.03,0.04 --data $DATA/merged2 --init-from $RUNS/cpu-ms-ft2 \
    --set data.train_list=trainingset_mesh2med.txt \
    --set train.epochs=22 --set train.learning_rate=3e-4
# stage 6: fine-tune stage 5 with the squared normal loss
train cpu-ms-sq --scales 0.03,0.04 --data $DATA/merged2 --init-from $RUNS/cpu-ms-ft4 \
    --set data.train_list=trainingset_mesh2med.txt \
    --set train.epochs=16 --set train.learning_rate=3e-4 --set train.normal_loss=squared
# stage 7: fine-tune stage 6 with the seed-2 draw
train cpu-ms-sq2 --scales 0.03,0.04 --data $DATA/merged4 --init-from $RUNS/cpu-ms-sq \
    --set data.train_list=trainingset_mesh3.txt \
    --set train.epochs=12 --set train.learning_rate=2e-4 --set train.normal_loss=squared
# stage 8: fine-tune stage 7 twice (seeds 0 and 1) with the seed-3 draw
train cpu-ms-sq3 --scales 0.03,0.04 --data $DATA/merged5 --init-from $RUNS/cpu-ms-sq2 \
    --set data.train_list=trainingset_mesh4.txt \
    --set train.epochs=9 --set train.learning_rate=2e-4 --set train.normal_loss=squared
train cpu-ms-sq3b --scales 0.03,0.04 --data $DATA/merged5 --init-from $RUNS/cpu-ms-sq2 \
    --set data.train_list=trainingset_mesh4.txt \
    --set train.epochs=9 --set train.learning_rate=2e-4 --set train.normal_loss=squared \
    --set train.seed=1

# 3. bbox-v1: the uniform weight average of stage 7 and both stage-8 runs (a model soup).
jaxnormals export $RUNS/cpu-ms-sq2 $RUNS/cpu-ms-sq3 $RUNS/cpu-ms-sq3b -o "$BBOX_EXPORT"
echo "bbox-v1: $BBOX_EXPORT"
