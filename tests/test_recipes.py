"""The recipes (recipes/*.sh): they parse, every command they would run parses with its own
tool's flags (train.py's --set fields included), bbox-v1.sh's last run is the configuration
the committed bbox-v1 weights were trained with, and (slow) the smoke mode runs end to end."""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RECIPES = sorted((ROOT / "recipes").glob("*.sh"))

# A stand-in for `python` and `jaxnormals`: logs each command instead of running it (a train
# run's folder is made so the recipe can mark it finished), and passes `python -c` through.
STUB = r"""
python() {
    if [ "$1" = -c ]; then command python "$@"; return; fi
    printf '%s\n' "python $(printf '%q ' "$@")" >> "$RECIPE_LOG"
    local prev=
    for a in "$@"; do [ "$prev" = --workdir ] && mkdir -p "$a"; prev=$a; done
}
jaxnormals() { printf '%s\n' "jaxnormals $(printf '%q ' "$@")" >> "$RECIPE_LOG"; }
export -f python jaxnormals
"""


def dry_run(tmp_path, script, **env):
    """The commands `script` would run (each a list of words), in order."""
    tmp_path.mkdir(parents=True, exist_ok=True)
    log = tmp_path / "commands.log"
    log.unlink(missing_ok=True)
    environ = {**os.environ, "RECIPE_LOG": str(log), "DATA": str(tmp_path / "data"),
               "RUNS": str(tmp_path / "runs"), **env}
    subprocess.run(["bash", "-c", STUB + f'bash {shlex.quote(str(script))}'], env=environ,
                   check=True, cwd=tmp_path, capture_output=True, text=True)
    return [shlex.split(line) for line in log.read_text().splitlines()]


@pytest.mark.parametrize("script", RECIPES, ids=lambda p: p.name)
def test_recipes_parse(script):
    subprocess.run(["bash", "-n", str(script)], check=True)


def _train_args(cmd):
    assert cmd[:2] == ["python", "train.py"], cmd
    return cmd[2:]


def test_every_command_parses(tmp_path):
    """Each dataset command parses with `datasets`' own parser and each train.py run builds a
    validated config (every --set field real, every value of its type)."""
    sys.path.insert(0, str(ROOT))
    import train
    from jaxnormals.datasets.__main__ import _parser

    for k, env in enumerate(({}, {"FROM_SCRATCH": "1"}, {"SMOKE": "1"})):
        cmds = dry_run(tmp_path / str(k), ROOT / "recipes" / "shipped.sh", **env)
        runs = [c for c in cmds if c[1:2] == ["train.py"]]
        assert len(runs) >= (11 if env.get("FROM_SCRATCH") else 1)
        for cmd in runs:
            train.build_config(train.parse_args(_train_args(cmd)))
        for cmd in cmds:
            if cmd[1:3] == ["-m", "jaxnormals.datasets"]:
                _parser().parse_args(cmd[3:])
        if env.get("SMOKE"):  # the smoke overrides come last, so they win
            assert all(c[-11:-1] == ["--set", "train.epochs=1", "--set",
                                     "data.patches_per_shape=1", "--set",
                                     "train.lr_schedule=constant", "--set",
                                     "train.learning_rate=1e-4", "--set",
                                     "data.val_points_per_cloud=5"] for c in runs)
            assert all(c[c.index("--out") + 1].startswith(str(tmp_path))
                       for c in cmds if "--out" in c)


def test_from_scratch_starts_stage_9_from_the_bbox_recipe(tmp_path):
    plain = dry_run(tmp_path / "plain", ROOT / "recipes" / "shipped.sh")
    knn = [c for c in plain if "--workdir" in c and c[c.index("--workdir") + 1].endswith("knn1")]
    assert knn[0][knn[0].index("--init-from") + 1] == "jaxnormals/weights/bbox-v1"
    assert not any("cpu-ms" in " ".join(c) for c in plain)  # the lineage is not rerun
    export = str(tmp_path / "runs" / "bbox-v1-export")
    cmds = dry_run(tmp_path, ROOT / "recipes" / "shipped.sh", FROM_SCRATCH="1")
    soup = [c for c in cmds if c[:2] == ["jaxnormals", "export"] and export in c]
    assert soup and soup[0][-2:] == ["-o", export]
    knn = [c for c in cmds if "--workdir" in c and c[c.index("--workdir") + 1].endswith("knn1")]
    assert cmds.index(soup[0]) < cmds.index(knn[0])
    assert knn[0][knn[0].index("--init-from") + 1] == export
    # bbox-v1.sh alone never writes the committed weights
    alone = dry_run(tmp_path, ROOT / "recipes" / "bbox-v1.sh")
    outs = [c[c.index("-o") + 1] for c in alone if c[:2] == ["jaxnormals", "export"]]
    assert outs == [export] and not any("jaxnormals/weights" in o for o in outs)


def test_the_shipped_export_writes_the_tuned_settings_and_leaves_the_wide_tier_off(tmp_path):
    """The last stage's export sets the fast path's threshold, the compute dtype, the shared
    tier's angle, the neighbour filter, the small scale's frames (and their neighbour
    counts) and the denoised view as the shipped config has them; the wide tier
    stays off."""
    from jaxnormals import config as config_lib

    cmds = dry_run(tmp_path, ROOT / "recipes" / "shipped.sh")
    export = [c for c in cmds if c[:2] == ["jaxnormals", "export"]][-1]
    sets = [export[i + 1] for i, word in enumerate(export) if word == "--set"]
    assert sets == ["inference.fast_variation=0.004", "inference.dtype=auto",
                    "inference.share_angle=16", "inference.filter_neighbours=12",
                    "inference.frame_flips=4", "inference.frame_scales=0",
                    "inference.frame_min_weight=0.1", "inference.frame_neighbours=56,64,72",
                    "inference.denoise_neighbours=64", "inference.denoise_stride=8",
                    "inference.filter_complete_weight=0.99"]
    shipped = config_lib.load_json(ROOT / "jaxnormals/weights/default/config.json")
    built = config_lib.validate(config_lib.override(
        config_lib.Config(model=shipped.model), sets))  # the frames need the model's PCA frame
    assert built.inference == shipped.inference
    assert shipped.inference.wide_variation == 0
    assert shipped.inference.filter_neighbours == 12
    assert (shipped.inference.frame_flips, shipped.inference.frame_scales,
            shipped.inference.frame_min_weight, shipped.inference.frame_neighbours) == (
                4, (0,), 0.1, (56, 64, 72))
    assert (shipped.inference.denoise_neighbours, shipped.inference.denoise_min_weight,
            shipped.inference.denoise_stride) == (64, 0.99, 8)
    assert shipped.inference.filter_complete_weight == 0.99


def test_bbox_recipe_reproduces_the_bbox_v1_config(tmp_path):
    """The recipe's stage 8b (the last run averaged, whose config ships beside bbox-v1) builds
    the same config as jaxnormals/weights/bbox-v1/config.json, but for its folders; and the
    soup averages stage 7 and both stage-8 runs, each run started from the one before."""
    sys.path.insert(0, str(ROOT))
    import train
    from jaxnormals import config as config_lib

    cmds = dry_run(tmp_path, ROOT / "recipes" / "bbox-v1.sh")
    runs = {c[c.index("--workdir") + 1].rsplit("/", 1)[1]: c for c in cmds if "--workdir" in c}
    assert list(runs) == ["cpu-0.03", "cpu-0.05", "cpu-ms", "cpu-ms-ft", "cpu-ms-ft2",
                          "cpu-ms-ft4", "cpu-ms-sq", "cpu-ms-sq2", "cpu-ms-sq3", "cpu-ms-sq3b"]
    built = train.build_config(train.parse_args(_train_args(runs["cpu-ms-sq3b"])))
    shipped = config_lib.load_json(ROOT / "jaxnormals/weights/bbox-v1/config.json")
    assert built.data.data_dir == str(tmp_path / "data" / "merged5")
    assert built.train.init_from == (str(tmp_path / "runs" / "cpu-ms-sq2"),)
    unfold = {"data": {"data_dir": None}, "train": {"init_from": ()}}
    as_dict = [config_lib.to_dict(c) for c in (built, shipped)]
    for d in as_dict:
        for section, fields in unfold.items():
            d[section].update(fields)
    assert as_dict[0] == as_dict[1]
    chain = {run: ",".join(Path(r).name for r in c[c.index("--init-from") + 1].split(","))
             for run, c in runs.items() if "--init-from" in c}
    assert chain == {"cpu-ms": "cpu-0.03,cpu-0.05", "cpu-ms-ft": "cpu-ms",
                     "cpu-ms-ft2": "cpu-ms-ft", "cpu-ms-ft4": "cpu-ms-ft2",
                     "cpu-ms-sq": "cpu-ms-ft4", "cpu-ms-sq2": "cpu-ms-sq",
                     "cpu-ms-sq3": "cpu-ms-sq2", "cpu-ms-sq3b": "cpu-ms-sq2"}
    soup = [c for c in cmds if c[:2] == ["jaxnormals", "export"]][0]
    assert [Path(r).name for r in soup[2:-2]] == ["cpu-ms-sq2", "cpu-ms-sq3", "cpu-ms-sq3b"]


@pytest.mark.slow
def test_smoke_mode_runs_the_whole_lineage(tmp_path):
    """SMOKE=1 FROM_SCRATCH=1: every dataset, merge, stage (1-9), the threshold and both
    exports, on tiny data for 1 epoch (tens of minutes on a busy 2-core machine)."""
    env = {**os.environ, "SMOKE": "1", "FROM_SCRATCH": "1", "SMOKE_DIR": str(tmp_path),
           "PYTHONPATH": str(ROOT)}
    subprocess.run(["bash", str(ROOT / "recipes" / "shipped.sh")], env=env, check=True,
                   capture_output=True, text=True)
    from jaxnormals.inference import load_model

    bbox = load_model(tmp_path / "runs" / "bbox-v1-export")
    shipped = load_model(tmp_path / "runs" / "shipped-export")
    assert bbox.config.model.neighbourhood == "bbox"
    assert shipped.config.model.neighbourhood == "knn"
    assert (tmp_path / "data" / "merged5" / "trainingset_mesh4.txt").is_file()
