"""Several processes on JAX's own distribution: two real CPU processes on localhost.

Each two-process test starts two Python processes that call `jax.distributed.initialize`
with a coordinator on 127.0.0.1 (Gloo collectives on CPU) and checks the result against one
process: prediction bit for bit (the files written are byte-identical), training bit for
bit against one process holding as many CPU devices (the same SPMD program per device). The
pure pieces and the local-device split run by default; the two-process tests with ``-m slow``.
"""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import chex
import jax
import numpy as np
import pytest

from jaxnormals import config as config_lib
from jaxnormals import distributed, inference, training
from jaxnormals.cli import main as cli_main
from jaxnormals.inference import BLOCK, load_model
from jaxnormals.options import PredictOptions
from jaxnormals.sampling import PatchSampler, TrainBatches

from .conftest import CONFIGS, unit_sphere

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT_S = 900  # generous: a loaded 2-core machine compiles slowly; a hang fails


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def env(**extra: str) -> dict[str, str]:
    """The environment of a child process: CPU, this checkout's package, `extra`."""
    out = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT))
    out.pop("XLA_FLAGS", None)
    out.update(extra)
    return out


def run_processes(commands: list[list[str]], cwd: Path) -> list[subprocess.CompletedProcess]:
    """Runs the commands side by side (one per process) and waits for all of them."""
    procs = [subprocess.Popen(c, cwd=cwd, env=env(), stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for c in commands]
    done = []
    try:
        for p in procs:
            out, err = p.communicate(timeout=TIMEOUT_S)
            done.append(subprocess.CompletedProcess(p.args, p.returncode, out, err))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    for d in done:
        assert d.returncode == 0, d.stderr[-4000:]
    return done


def distributed_flags(port: int, process: int) -> list[str]:
    """`jaxnormals predict`'s one-value form: --distributed HOST:PORT,P,I."""
    return ["--distributed", f"127.0.0.1:{port},2,{process}"]


def train_distributed_flags(port: int, process: int) -> list[str]:
    """train.py's flags (shared with evaluate.py through `flags.add_distributed`)."""
    return ["--distributed", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
            "--process-id", str(process)]


# --- pure pieces, in this process -------------------------------------------------------


def test_process_rows_tile_the_range_in_aligned_shares():
    for n in (0, 1, 127, 128, 129, 1000, 1031):
        for count in (1, 2, 3, 5):
            shares = [distributed.process_rows(n, align=BLOCK, index=i, count=count)
                      for i in range(count)]
            assert shares[0][0] == 0 and shares[-1][1] == n
            assert all(a[1] == b[0] for a, b in zip(shares, shares[1:], strict=False))
            assert all(lo % BLOCK == 0 for lo, _ in shares)
            sizes = [hi - lo for lo, hi in shares]
            assert max(sizes) - min(sizes) <= BLOCK
    with pytest.raises(Exception, match="index"):
        distributed.process_rows(10, index=2, count=2)


def test_assign_files_balances_by_size_deterministically():
    owners = distributed.assign_files([100, 10, 90, 5, 5], count=2)
    assert owners == [0, 1, 1, 0, 1]  # loads 105 and 105
    assert distributed.assign_files([1, 1, 1], count=3) == [0, 1, 2]
    assert distributed.assign_files([], count=2) == []


def test_one_process_collectives_are_the_identity():
    rows = np.arange(12, dtype=np.float64).reshape(4, 3) / 7
    np.testing.assert_array_equal(distributed.gather_rows(rows), rows)
    np.testing.assert_array_equal(distributed.agree_max([0, 2]), [0, 2])
    assert distributed.broadcast_float(0.1) == 0.1
    assert distributed.mesh_rows(training.batch_sharding(training.data_mesh()), 16) == (0, 16)


def test_initialize_checks_its_arguments_before_jax():
    with pytest.raises(Exception, match="process-id"):
        distributed.initialize("127.0.0.1:1", 2, 5)
    with pytest.raises(Exception, match="host:port"):
        distributed.initialize("127.0.0.1", 2, 0)
    with pytest.raises(Exception, match="JAX_NUM_PROCESSES"):
        distributed.initialize(environ={"JAX_NUM_PROCESSES": "two"})


def test_cli_refuses_a_process_index_out_of_range(capsys):
    with pytest.raises(SystemExit) as stop:
        cli_main(["predict", "a.xyz", "-o", "b.xyz", "--distributed", "h:1,2,2"])
    assert stop.value.code == 2
    assert "the process index 2 must be below the number of processes 2" in \
        capsys.readouterr().err


def test_train_batches_rows_of_shards_rebuild_the_sharded_batch():
    rng = np.random.default_rng(0)
    samplers = [PatchSampler(rng.normal(size=(300, 3)), rng.normal(size=(300, 3)),
                             scales=(0.2,), num_points=16) for _ in range(3)]
    common = dict(patches_per_shape=40, batch_size=8, seed=3, epoch=1)
    whole = TrainBatches(samplers, shards=2, **common)
    halves = [TrainBatches(samplers, shards=2, rows=r, **common) for r in ((0, 4), (4, 8))]
    odd = TrainBatches(samplers, shards=2, rows=(3, 7), **common)  # straddles both shards
    for b in (0, 5):
        full = whole.batch(b)
        joined = [np.concatenate([h.batch(b).patches for h in halves])]
        np.testing.assert_array_equal(joined[0], full.patches)
        np.testing.assert_array_equal(halves[1].batch(b).plane_labels, full.plane_labels[4:])
        np.testing.assert_array_equal(odd.batch(b).patches, full.patches[3:7])
    # One shard is the stream of earlier versions: one generator for the whole batch.
    legacy = TrainBatches(samplers, **common).batch(2)
    assert not np.array_equal(legacy.patches, whole.batch(2).patches)
    with pytest.raises(Exception, match="shards"):
        TrainBatches(samplers, shards=3, **common)


# --- local devices (one process, two fake CPU devices) ----------------------------------


def test_prediction_splits_each_batch_over_local_devices(tmp_path):
    """Two local devices give one device's outputs bit for bit: `batch_size` is per device,
    so each device runs the one-device program on batches of the same shape. (Half-height
    batches would not: XLA's CPU kernels may block a sum differently for a shorter matrix,
    which changed the normals by 9e-7 on an AMD EPYC with AVX512.)"""
    script = f"""
import json, sys, jax, numpy as np
sys.path.insert(0, {str(ROOT)!r})
from tests.conftest import unit_sphere
from jaxnormals.config import load_preset
from jaxnormals.inference import random_model, run_network
model = random_model(load_preset({str(CONFIGS / 'tiny.py')!r}), seed=0)
points = unit_sphere(600)
both = run_network(model, points, batch_size=30)
one = run_network(model, points, batch_size=30, devices=jax.local_devices()[:1])
same = jax.tree.leaves(jax.tree.map(np.array_equal, both, one))
print(json.dumps({{"devices": len(jax.local_devices()), "same": all(same) and len(same) > 2}}))
"""
    proc = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True,
                          text=True, timeout=TIMEOUT_S,
                          env=env(XLA_FLAGS="--xla_force_host_platform_device_count=2"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["devices"] == 2
    assert result["same"]


# --- two processes ----------------------------------------------------------------------


def flat_and_curved(n: int, seed: int = 0) -> np.ndarray:
    """A plane square (flat: the fast path's) beside a sphere (curved: the network's)."""
    rng = np.random.default_rng(seed)
    plane = np.c_[rng.uniform(-1, 1, size=(n // 2, 2)), np.zeros(n // 2)]
    return np.concatenate([plane, unit_sphere(n - n // 2, seed) + [3.0, 0, 0]]).astype(
        np.float32)


def printed(proc: subprocess.CompletedProcess) -> list[str]:
    """Our stdout lines (Gloo's C++ code prints its connection line there too)."""
    return [x for x in proc.stdout.splitlines() if not x.startswith("[Gloo]")]


@pytest.mark.slow
@pytest.mark.parametrize("extra", [
    ["--set", "inference.fast_variation=0.01", "--set", "inference.wide_variation=0.05"],
    ["--neighbourhood", "knn:40", "--set", "inference.share_angle=20"],
    ["--neighbourhood", "knn:40", "--set", "inference.share_angle=20",
     "--set", "inference.filter_neighbours=8"],
    ["--neighbourhood", "knn:40", "--set", "inference.wide_variation=0.05",
     "--set", "inference.share_angle=20"],
    ["--neighbourhood", "knn:40", "--set", "inference.denoise_neighbours=16",
     "--set", "inference.denoise_stride=4"],
    ["--neighbourhood", "knn:40"]],
    ids=["bbox-fast", "knn-shared", "knn-shared-filter", "knn-wide-shared", "knn-view-stride",
         "knn"])
def test_two_processes_predict_one_cloud_as_one_process(exported, tmp_path, extra, capsys):
    cloud = tmp_path / "cloud.xyz"
    np.savetxt(cloud, flat_and_curved(1331), fmt="%.6f")  # uneven shares, several blocks
    common = ["predict", str(cloud), "--ckpt", str(exported),
              "--set", "inference.chunk_size=256", *extra]
    assert cli_main([*common, "-o", str(tmp_path / "one.xyz")]) == 0
    one = capsys.readouterr().out.splitlines()
    port = free_port()
    two = run_processes([[sys.executable, "-m", "jaxnormals", *common, "-o",
                          str(tmp_path / "two.xyz"), *distributed_flags(port, i)]
                         for i in range(2)], tmp_path)
    assert (tmp_path / "two.xyz").read_bytes() == (tmp_path / "one.xyz").read_bytes()
    # Process 0 reports (the lines of one process but for the output name and the speed);
    # process 1 prints nothing.
    assert printed(two[1]) == []
    assert len(printed(two[0])) == len(one) == 2
    assert "1331 points" in printed(two[0])[1]
    if "inference.share_angle=20" in extra:  # the tier ran: anchors and shares cross
        assert ", shared " in printed(two[0])[0]
    if "inference.denoise_stride=4" in extra:  # the view ran, its anchors across processes
        off = tmp_path / "off.xyz"
        assert cli_main([*common, "--set", "inference.denoise_neighbours=0", "-o", str(off)]) == 0
        assert off.read_bytes() != (tmp_path / "one.xyz").read_bytes()
    if "inference.wide_variation=0.05" in extra and "inference.share_angle=20" in extra:
        assert ", wide PCA " in printed(two[0])[0]  # tested at anchors, shared across


@pytest.mark.slow
def test_two_processes_share_many_files_as_one_process(exported, tmp_path, capsys):
    inputs = tmp_path / "in"
    inputs.mkdir()
    for i, n in enumerate((300, 500, 400)):
        np.savetxt(inputs / f"c{i}.xyz", flat_and_curved(n, seed=i), fmt="%.6f")
    common = ["predict", str(inputs), "--ckpt", str(exported)]
    assert cli_main([*common, "-o", str(tmp_path / "one")]) == 0
    capsys.readouterr()
    port = free_port()
    two = run_processes([[sys.executable, "-m", "jaxnormals", *common, "-o",
                          str(tmp_path / "two"), *distributed_flags(port, i)]
                         for i in range(2)], tmp_path)
    names = sorted(p.name for p in (tmp_path / "one").iterdir())
    assert names == ["c0.xyz", "c1.xyz", "c2.xyz"]
    assert sorted(p.name for p in (tmp_path / "two").iterdir()) == names
    for name in names:
        assert (tmp_path / "two" / name).read_bytes() == (tmp_path / "one" / name).read_bytes()
    # Process 0 reports every file (two lines each) and the count, process 1 nothing.
    assert printed(two[1]) == []
    assert len(printed(two[0])) == 7 and printed(two[0])[-1] == "3 written, 0 skipped, 0 failed"
    assert all(f"{name}:" in two[0].stdout for name in names)


def write_pcpnet(folder: Path) -> Path:
    """A minimal PCPNet-layout dataset: two training clouds, one validation cloud."""
    folder.mkdir()
    rng = np.random.default_rng(0)
    shapes = {"sphere": unit_sphere(400, seed=1)}
    plane = np.c_[rng.uniform(-1, 1, size=(400, 2)), 0.01 * rng.normal(size=400)]
    shapes["plane"] = plane
    shapes["val"] = unit_sphere(300, seed=2) * 2.0
    normals = {"sphere": shapes["sphere"], "plane": np.tile([0.0, 0, 1], (400, 1)),
               "val": shapes["val"] / 2.0}
    for name, pts in shapes.items():
        np.savetxt(folder / f"{name}.xyz", pts, fmt="%.6f")
        np.savetxt(folder / f"{name}.normals", normals[name], fmt="%.6f")
    (folder / "train.txt").write_text("sphere\nplane\n")
    (folder / "val.txt").write_text("val\n")
    return folder


@pytest.mark.slow
def test_two_processes_train_as_one_process(tmp_path):
    """Two processes, each sampling its half of every batch and holding one CPU device, train
    bit for bit as one process holding two CPU devices, with the tiny preset as it trains
    (Adam, max pooling).

    Why exact: both runs execute the same SPMD program, one shard per device, so each device
    computes the same bits; every cross-device reduction (the gradient mean, BatchNorm's batch
    statistics) then adds two per-device partials, and a + b == b + a in IEEE arithmetic, so
    the reduction's order cannot change the result either. No tolerance is needed, and none is
    CPU-dependent. Validation runs in each process on its own devices (one here, two in the
    single process): `run_network`'s batches are per device, so every device runs the same
    program on the same rows and the RMSE is exact too. (One device against two in training
    is a different blocking of every sum; that step is checked to rounding in
    test_training's one-against-two-devices test.)
    """
    data = write_pcpnet(tmp_path / "data")
    # 2 shapes x 32 patches / 16 = 4 steps, then validation and the checkpoints.
    overrides = [f"data.data_dir={data}", "data.train_list=train.txt",
                 "data.val_list=val.txt", "train.epochs=1", "data.batch_shards=2"]
    command = [sys.executable, str(ROOT / "train.py"), "--config", str(CONFIGS / "tiny.py"),
               "--no-progress", *[a for o in overrides for a in ("--set", o)]]
    one = subprocess.run(command + ["--workdir", str(tmp_path / "one")], cwd=tmp_path,
                         env=env(XLA_FLAGS="--xla_force_host_platform_device_count=2"),
                         capture_output=True, text=True, timeout=TIMEOUT_S)
    assert one.returncode == 0, one.stderr[-4000:]
    port = free_port()
    two = run_processes([command + ["--workdir", str(tmp_path / "two")]
                         + train_distributed_flags(port, i) for i in range(2)], tmp_path)
    alone, summary = json.loads(printed(one)[-1]), json.loads(printed(two[0])[-1])
    assert summary["steps"] == alone["steps"] == 4, (summary, alone)
    assert printed(two[1]) == [], two[1].stdout
    # Both processes saved one process's final state exactly, after real updates.
    config = config_lib.override(config_lib.load_preset(CONFIGS / "tiny.py"), overrides)
    start = training.create_train_state(config, jax.random.key(config.train.seed)).variables
    saved = load_model(tmp_path / "two", which="last").variables
    final = load_model(tmp_path / "one", which="last").variables
    moved = jax.tree.map(lambda a, b: float(np.abs(np.asarray(a) - np.asarray(b)).max()),
                         final["params"], jax.device_get(start["params"]))
    assert max(jax.tree.leaves(moved)) > 1e-3, moved
    chex.assert_trees_all_equal(saved, final)
    assert summary["val_rmse"] == alone["val_rmse"], (summary, alone)
    # Process 0 alone wrote the log and the header, with the shards saved resolved.
    logged, single = ([json.loads(x) for x in (tmp_path / run / "metrics.jsonl").read_text()
                       .split("\n") if x] for run in ("two", "one"))
    assert len(logged) == len(single) == 2
    timing = ("patches_per_s", "wall_s")
    assert ([{k: v for k, v in r.items() if k not in timing} for r in logged]
            == [{k: v for k, v in r.items() if k not in timing} for r in single])
    assert "loss" in logged[0] and "val_rmse" in logged[1]
    assert config_lib.load_json(tmp_path / "two" / "config.json").data.batch_shards == 2


def test_single_process_prediction_is_unchanged_by_the_split_flag(tiny):
    """`across_processes` with one process is the plain path (no collective runs)."""
    points = flat_and_curved(500)
    options = PredictOptions(settings=("inference.fast_variation=0.01",
                                       "inference.chunk_size=128"))
    a = inference.cloud_normals(tiny, points, options)
    b = inference.cloud_normals(tiny, points, options, across_processes=True)
    np.testing.assert_array_equal(a.normals, b.normals)
    np.testing.assert_array_equal(a.sources, b.sources)
