# Sourced by the recipes when SMOKE=1: every step runs, on tiny data for 1 epoch, so the whole
# command chain (datasets, merges, each stage's --init-from, the export) is proven in minutes.
# The figures it makes mean nothing. Data, runs and exports go under SMOKE_DIR (default
# ${TMPDIR:-/tmp}/jaxnormals-smoke) unless DATA, RUNS, BBOX_EXPORT or SHIPPED are given, so a
# smoke run never writes data/, runs/ or jaxnormals/weights/.
SMOKE_DIR=${SMOKE_DIR:-${TMPDIR:-/tmp}/jaxnormals-smoke}
DATA=${DATA:-$SMOKE_DIR/data}
RUNS=${RUNS:-$SMOKE_DIR/runs}
SHIPPED=${SHIPPED:-$RUNS/shipped-export}
SMOKE_POINTS=${SMOKE_POINTS:-1000}  # points per cloud (rooms: 3x), above knn's 455 neighbours

smoke_datasets() {  # the dataset command with tiny clouds: later flags override the recipe's
    local extra=()
    case $1 in
        builtin|meshes) extra=(--num-points $SMOKE_POINTS --num-pidx 20) ;;
        scenes) extra=(--num-points $((3 * SMOKE_POINTS)) --num-pidx 20 --count 1 --objects 2) ;;
    esac
    python -m jaxnormals.datasets "$@" "${extra[@]}"
}
D=smoke_datasets
# 1 epoch of 1 patch per cloud (1-9 steps), at one constant learning rate: the stages'
# training steps then compile to few distinct programs, which the compilation cache below
# compiles once (compiling dominates a smoke run).
TRAIN_SET=(--set train.epochs=1 --set data.patches_per_shape=1 --set train.lr_schedule=constant
           --set train.learning_rate=1e-4 --set data.val_points_per_cloud=5 --no-progress)
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$SMOKE_DIR/jax-cache}
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0 JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES=0
