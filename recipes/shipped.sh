#!/usr/bin/env bash
# The shipped model (jaxnormals/weights/default), from a clean clone, in one command:
#
#     bash recipes/shipped.sh            # MESHES=../shared/meshes/train by default
#
# Resumable: each step is skipped when its output is complete (a dataset folder with its
# completion marker, a run folder with its final checkpoint), and an interrupted training
# run continues with --resume. Stage 9 starts from the stage-8 weights of the bbox lineage
# (BBOX, default the committed jaxnormals/weights/bbox-v1) and fine-tunes them with knn
# patches on clouds at many densities and scene scale; stage 10 fine-tunes stage 9 at
# 64 + 256 neighbours, and stage 11 trains stage 10 for 5 more epochs. The whole lineage
# from scratch:
#
#     FROM_SCRATCH=1 bash recipes/shipped.sh   # recipes/bbox-v1.sh first, stage 9 from its export
#
# SMOKE=1 runs every step on tiny data for 1 epoch (recipes/smoke.sh), outside the repository.
set -euo pipefail
cd "$(dirname "$0")/.."
D="python -m jaxnormals.datasets"
TRAIN_SET=()  # overrides after each step's own (recipes/smoke.sh's)
[ -z "${SMOKE:-}" ] || source recipes/smoke.sh
MESHES=${MESHES:-../shared/meshes/train}
DATA=${DATA:-data}
RUNS=${RUNS:-runs}
SHIPPED=${SHIPPED:-jaxnormals/weights/default}  # where the shipped model is written
BBOX=${BBOX:-jaxnormals/weights/bbox-v1}  # stage 9's starting weights
if [ -n "${FROM_SCRATCH:-}" ]; then
    BBOX=${BBOX_EXPORT:-$RUNS/bbox-v1-export}
    MESHES=$MESHES DATA=$DATA RUNS=$RUNS BBOX_EXPORT=$BBOX bash recipes/bbox-v1.sh
fi

done_dataset() { [ -f "$1/.jaxnormals-dataset.json" ]; }

# 1. Datasets (about 3 minutes): the built-in shapes, the 33 meshes at 100k (with a crop of
#    each training mesh), 25k, 10k and 5k points, furnished rooms (train / validation / test
#    meshes), and the held-back 100k clouds with 20 far stray points each.
done_dataset $DATA/builtin || $D builtin --out $DATA/builtin
done_dataset $DATA/m100k || $D meshes --meshes $MESHES --out $DATA/m100k --crops 1 --seed 0
done_dataset $DATA/m25k || $D meshes --meshes $MESHES --out $DATA/m25k --num-points 25000 \
    --size-tag 25k --seed 1
done_dataset $DATA/m10k || $D meshes --meshes $MESHES --out $DATA/m10k --num-points 10000 \
    --size-tag 10k --seed 2
done_dataset $DATA/m5k || $D meshes --meshes $MESHES --out $DATA/m5k --num-points 5000 \
    --size-tag 5k --splits train validation --seed 3
done_dataset $DATA/scenes-train || $D scenes --meshes $MESHES --out $DATA/scenes-train \
    --split train --count 8 --seed 0
done_dataset $DATA/scenes-val || $D scenes --meshes $MESHES --out $DATA/scenes-val \
    --split validation --count 2 --seed 1
done_dataset $DATA/scenes-test || $D scenes --meshes $MESHES --out $DATA/scenes-test \
    --split test --count 3 --seed 2
done_dataset $DATA/m100k-strays || $D strays --data $DATA/m100k --out $DATA/m100k-strays --count 20
done_dataset $DATA/varied || $D merge --out $DATA/varied $DATA/builtin $DATA/m100k $DATA/m25k \
    $DATA/m10k $DATA/m5k $DATA/scenes-train $DATA/scenes-val

# 2. Stage 9: fine-tune with knn patches (256 and 455 neighbours, K = 256 points per patch).
train() {  # train RUN ARGS...: runs, resumes, or skips a finished run
    local run=$1; shift
    if [ -f "$RUNS/$run/finished" ]; then return; fi
    local resume=()
    [ -d "$RUNS/$run/checkpoints/last" ] && resume=(--resume)
    python train.py --config configs/cpu.py --scales 0.03,0.04 --data $DATA/varied \
        --workdir "$RUNS/$run" "${resume[@]}" "$@" "${TRAIN_SET[@]}"
    touch "$RUNS/$run/finished"
}
train knn1 --init-from "$BBOX" --set model.neighbourhood=knn \
    --set model.num_points=256 --set train.normal_loss=squared --set train.learning_rate=3e-4 \
    --set train.epochs=6 --set data.patches_per_shape=100

# 3. Stage 10: a small and a large neighbourhood for the gate to choose between (64 and 256
#    neighbours; the 64-point scale is its 64 points tiled 4 times, which inference runs at a
#    quarter of the work), fine-tuned from stage 9 on the same clouds.
KNN_64_256=(--set model.neighbourhood=knn --set model.neighbours=64,256
            --set model.num_points=256 --set train.normal_loss=squared
            --set train.learning_rate=2e-4 --set train.epochs=5 --set data.patches_per_shape=100)
train knn2 --init-from $RUNS/knn1 "${KNN_64_256[@]}"

# 4. Stage 11: stage 10 fine-tuned 5 more epochs with the same settings (a new cosine cycle
#    from 2e-4). Chosen on validation against a weighted-fit head fine-tuned the same way
#    (model.normal_head=weighted_fit, model.fit_residual=true, train.plane_loss_weight=0:
#    15.85 against 15.81 degrees on the training loop's validation; MODEL_CARD.md).
train knn3 --init-from $RUNS/knn2 "${KNN_64_256[@]}"

# 5. The inference settings written with the weights. The fast path's threshold (0.004) and
#    the shared tier's angle (16 degrees, with the config's stride 4, 48 neighbours, 6
#    anchors) were chosen together on validation by `bench/tune_shared_tier.py
#    --fast-variations ...` (whole-cloud predictions of every validation point: about 40
#    minutes here without its cache, so not re-run by this recipe; bench/README.md, "The fast
#    path and the shared tier, per density"): every density within 0.35% of the network
#    everywhere. `bench/tune_fast_path.py` alone (500 `.pidx` points per cloud, the mean only)
#    chose 0.016, which cost 1.4-1.7% on the held-back splits. The wide tier ships off
#    (inference.wide_variation = 0: with 512 points at 0.016 it cost 2.26% on the held-back
#    100k clouds, docs/NEIGHBOURHOODS.md); `jaxnormals predict --preset fast` turns it on
#    (at 0.016) for noisy dense scans. Prediction computes in bfloat16 where the hardware's
#    bf16 matmuls are fast (inference.dtype auto: a GPU, a CPU with AMX or AVX512-BF16),
#    float32 elsewhere.
#    The neighbour filter (inference.filter_neighbours = 12, filter_angle 25 degrees: each
#    network normal moved towards its 12 nearest normals within 25 degrees, by the gate's
#    weight of the large scale) was chosen on validation by `bench/inference_variants.py`
#    and checked on whole validation clouds by `bench/whole_cloud.py` (MODEL_CARD.md, "After
#    stage 11"); `--preset fast` turns it off.
#    The small scale in four PCA frames where the gate gives it more than 0.1 of the weight
#    (inference.frame_flips = 4, frame_scales = 0, frame_min_weight = 0.1) was chosen on
#    validation (MODEL_CARD.md, "The small scale's frames where the gate reads it"), and
#    its frames at 56, 64 and 72 neighbours (inference.frame_neighbours) too (MODEL_CARD.md,
#    "The small scale at three neighbour counts"); `--preset fast` runs one frame.
#    The denoised view (inference.denoise_neighbours = 64, with the config's
#    denoise_min_weight 0.99: where the gate gives the large scale more than 0.99, the network
#    also on the cloud projected onto the PCA planes of 64 nearest points, averaged in by that
#    weight) was chosen on
#    validation (MODEL_CARD.md, "The denoised view"); `--preset fast` turns it off. Its
#    network at every 8th point, shared to the others (inference.denoise_stride = 8), was
#    chosen on validation too (MODEL_CARD.md, "Session 33"). A sparse query's points above a
#    filter weight of 0.99 have their 12 nearest predicted too, so that the filter moves them
#    as on a whole cloud (inference.filter_complete_weight; MODEL_CARD.md, "Session 35").
jaxnormals export $RUNS/knn3 -o "$SHIPPED" --set inference.fast_variation=0.004 \
    --set inference.dtype=auto --set inference.share_angle=16 \
    --set inference.filter_neighbours=12 --set inference.frame_flips=4 \
    --set inference.frame_scales=0 --set inference.frame_min_weight=0.1 \
    --set inference.frame_neighbours=56,64,72 --set inference.denoise_neighbours=64 \
    --set inference.denoise_stride=8 --set inference.filter_complete_weight=0.99
echo "shipped: $SHIPPED"
