"""`datasets merge`: renamed sources, training-only sources, repeated training-list entries,
lists built on an earlier merge's list, and `datasets meshes --train` (an explicit subset)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import trimesh

from jaxnormals.datasets import pcpnet
from jaxnormals.datasets.__main__ import main as cli_main
from jaxnormals.datasets.builtin import MARKER
from jaxnormals.datasets.merge import merge_datasets
from jaxnormals.errors import ConfigError, InputError
from jaxnormals.io import (
    PCPNetShape,
    read_pcpnet_cloud,
    read_shape_list,
    write_pcpnet_cloud,
    write_shape_list,
)

MED = "_noise_white_5.00e-02"


def _dataset(folder, prefix, *, value=0.0):
    """A PCPNet folder like a mesh draw: training clouds P, P_med; validation Pv, Pv_med;
    test Pt (no noise) and Pt_med. Every point of a cloud is `value` + its index."""
    lists = {pcpnet.TRAINING_LIST: [prefix, prefix + MED],
             pcpnet.VALIDATION_LIST: [prefix + "v", prefix + "v" + MED],
             "testset_no_noise.txt": [prefix + "t"], "testset_med_noise.txt": [prefix + "t" + MED],
             pcpnet.TEST_ALL_LIST: [prefix + "t", prefix + "t" + MED]}
    for k, name in enumerate(n for names in lists.values() for n in names):
        pts = np.full((4, 3), value + k, np.float32)
        write_pcpnet_cloud(folder, PCPNetShape(name, pts, np.tile(np.float32([0, 0, 1]), (4, 1)),
                                              None, np.arange(2)))
    for list_file, names in lists.items():
        write_shape_list(folder / list_file, list(dict.fromkeys(names)))
    return folder


@pytest.fixture
def sources(tmp_path):
    """Two 'datasets' like the built-in one and a mesh draw, and two more draws of the same
    names (as datasets meshes --seed 1, 2 write them)."""
    return {"b": _dataset(tmp_path / "b", "shape"), "m": _dataset(tmp_path / "m", "bunny"),
            "m1": _dataset(tmp_path / "m1", "bunny", value=100),
            "m2": _dataset(tmp_path / "m2", "bunny", value=200)}


def _list(folder, name=pcpnet.TRAINING_LIST):
    return read_shape_list(folder / name, check_exists=True)


def _med(names):
    return [n for n in names if "5.00e-02" in n]  # grep 5.00e-02


def test_plain_merge_unchanged(tmp_path, sources):
    out = merge_datasets(tmp_path / "o", sources["b"], sources["m"])
    for list_file in (pcpnet.TRAINING_LIST, pcpnet.VALIDATION_LIST, pcpnet.TEST_ALL_LIST):
        assert _list(out, list_file) == _list(sources["b"], list_file) + _list(sources["m"],
                                                                              list_file)
    assert sorted(p.name for p in out.glob("*.txt")) == sorted(
        [pcpnet.TRAINING_LIST, pcpnet.VALIDATION_LIST, "testset_no_noise.txt",
         "testset_med_noise.txt", pcpnet.TEST_ALL_LIST])
    link = out / "bunny.xyz"
    assert link.is_symlink() and os.readlink(link) == str((sources["m"] / "bunny.xyz").resolve())
    assert json.loads((out / MARKER).read_text()) == {
        "kind": "merged", "sources": [str(sources["b"].resolve()), str(sources["m"].resolve())]}


def test_same_names_refused_without_a_suffix(tmp_path, sources):
    with pytest.raises(InputError, match=r"'bunny' exists in both .*m and .*m1.*--suffix"):
        merge_datasets(tmp_path / "o", sources["m"], sources["m1"])
    # with a suffix they are distinct clouds, each linked to its own source file
    out = merge_datasets(tmp_path / "o", sources["m"], sources["m1"], suffix={sources["m1"]: "_s1"})
    assert _list(out) == ["bunny", "bunny" + MED, "bunny_s1", f"bunny{MED}_s1"]
    assert _list(out, pcpnet.VALIDATION_LIST) == [
        "bunnyv", f"bunnyv{MED}", "bunnyv_s1", f"bunnyv{MED}_s1"]
    for ext in (".xyz", ".normals", ".pidx"):
        assert os.readlink(out / f"bunny{MED}_s1{ext}") == str(
            (sources["m1"] / f"bunny{MED}{ext}").resolve())
    assert read_pcpnet_cloud(out, "bunny_s1").points[0, 0] == 100
    assert read_pcpnet_cloud(out, "bunny").points[0, 0] == 0
    # a suffix that still clashes (the second draw renamed like the third) is refused
    with pytest.raises(InputError, match="exists in both"):
        merge_datasets(tmp_path / "p", sources["m1"], sources["m2"],
                       suffix={sources["m1"]: "_s", sources["m2"]: "_s"})


def test_train_only_keeps_the_other_splits(tmp_path, sources):
    out = merge_datasets(tmp_path / "o", sources["b"], sources["m"], sources["m1"],
                         suffix={sources["m1"]: "_s1"}, train_only=[sources["m1"]])
    assert _list(out, pcpnet.VALIDATION_LIST) == ["shapev", f"shapev{MED}", "bunnyv",
                                                  f"bunnyv{MED}"]
    assert _list(out, pcpnet.TEST_ALL_LIST) == ["shapet", f"shapet{MED}", "bunnyt",
                                                f"bunnyt{MED}"]
    assert _list(out)[-2:] == ["bunny_s1", f"bunny{MED}_s1"]
    assert not list(out.glob("bunnyv*_s1*")) and not list(out.glob("bunnyt*_s1*"))


def test_repeat_a_source(tmp_path, sources):
    """Stage 3's list: (cat merged/trainingset, meshes/trainingset) > trainingset_meshx2."""
    out = merge_datasets(tmp_path / "o", sources["b"], sources["m"],
                         train_list="trainingset_meshx2.txt", repeat={str(sources["m"]): 2})
    b, m = _list(sources["b"]), _list(sources["m"])
    assert _list(out, "trainingset_meshx2.txt") == b + m + m
    assert _list(out) == b + m  # the plain list stays plain
    info = json.loads((out / MARKER).read_text())
    assert info["train_list"] == "trainingset_meshx2.txt" and info["train_entries"] == 6
    # three times, and the largest count of two matching rules
    out = merge_datasets(tmp_path / "p", sources["b"], sources["m"], train_list="x.txt",
                         repeat={str(sources["m"]): 2, f"{sources['m']}:5.00e-02": 3})
    assert _list(out, "x.txt") == b + m + m + _med(m)


def test_lineage_lists_equal_the_old_pipelines(tmp_path, sources):
    """Stages 4, 7 and 8: the lists MODEL_CARD once built with cat, grep and sed."""
    s = sources
    merged = merge_datasets(tmp_path / "merged", s["b"], s["m"])
    merged2 = merge_datasets(tmp_path / "merged2", merged, s["m1"], suffix={s["m1"]: "_s1"},
                             train_only=[s["m1"]], train_list="trainingset_mesh2med.txt",
                             repeat={f"{merged}:5.00e-02": 2, f"{s['m1']}:5.00e-02": 2})
    base, s1 = _list(merged), [n + "_s1" for n in _list(s["m1"])]
    mesh2med = base + s1 + _med(base) + [n + "_s1" for n in _med(_list(s["m1"]))]
    assert _list(merged2, "trainingset_mesh2med.txt") == mesh2med
    assert len(mesh2med) == 4 + 2 + 2 + 1
    assert _list(merged2, pcpnet.VALIDATION_LIST) == _list(merged, pcpnet.VALIDATION_LIST)
    # stage 7: the earlier list verbatim (its repeats kept) + the next draw
    s2dir = _dataset(tmp_path / "m2b", "bunny", value=300)
    merged4 = merge_datasets(tmp_path / "merged4", merged2, s2dir, suffix={s2dir: "_s2"},
                             train_only=[s2dir],
                             train_from={merged2: "trainingset_mesh2med.txt"},
                             train_list="trainingset_mesh3.txt")
    mesh3 = mesh2med + [n + "_s2" for n in _list(s2dir)]
    assert _list(merged4, "trainingset_mesh3.txt") == mesh3
    # stage 8: + a draw with its medium-noise clouds twice
    merged5 = merge_datasets(tmp_path / "merged5", merged4, s["m2"], suffix={s["m2"]: "_s3"},
                             train_only=[s["m2"]],
                             train_from={merged4: "trainingset_mesh3.txt"},
                             train_list="trainingset_mesh4.txt",
                             repeat={f"{s['m2']}:5.00e-02": 2})
    assert _list(merged5, "trainingset_mesh4.txt") == (
        mesh3 + ["bunny_s3", f"bunny{MED}_s3", f"bunny{MED}_s3"])
    # every name links to the original file of its draw (a merge of a merge, resolved)
    assert os.readlink(merged5 / "bunny_s1.xyz") == str((s["m1"] / "bunny.xyz").resolve())
    assert read_pcpnet_cloud(merged5, "bunny_s3").points[0, 0] == 200
    assert read_pcpnet_cloud(merged5, "bunny_s2").points[0, 0] == 300
    assert _list(merged5, pcpnet.VALIDATION_LIST) == _list(merged, pcpnet.VALIDATION_LIST)


def test_copy_with_suffix(tmp_path, sources):
    out = merge_datasets(tmp_path / "o", sources["m1"], suffix={sources["m1"]: "_s1"},
                         link=False)
    assert not (out / "bunny_s1.xyz").is_symlink()
    assert (out / "bunny_s1.xyz").read_bytes() == (sources["m1"] / "bunny.xyz").read_bytes()


def test_bad_options(tmp_path, sources):
    m, b = sources["m"], sources["b"]
    with pytest.raises(ConfigError, match="--repeat names .*elsewhere.*not one of the sources"):
        merge_datasets(tmp_path / "o", b, m, repeat={str(tmp_path / "elsewhere"): 2})
    with pytest.raises(ConfigError, match="count must be an integer >= 1"):
        merge_datasets(tmp_path / "o", b, m, repeat={str(m): 0})
    with pytest.raises(ConfigError, match="--suffix '_a/b'"):
        merge_datasets(tmp_path / "o", b, m, suffix={m: "_a/b"})
    with pytest.raises(ConfigError, match="--train-only names"):
        merge_datasets(tmp_path / "o", b, train_only=[m])
    with pytest.raises(ConfigError, match="--train-list 'validationset_whitenoise.txt'"):
        merge_datasets(tmp_path / "o", b, train_list=pcpnet.VALIDATION_LIST)


def test_cli_merge(tmp_path, sources):
    b, m, m1 = (str(sources[k]) for k in ("b", "m", "m1"))
    out = tmp_path / "o"
    assert cli_main(["merge", "--out", str(out), b, m, m1, "--suffix", f"{m1}=_s1",
                     "--train-only", m1, "--train-list", "t.txt", "--repeat", f"{m}:5.00e-02=2",
                     "--repeat", f"{m1}=3"]) == 0
    assert _list(out, "t.txt") == (
        ["shape", f"shape{MED}", "bunny", f"bunny{MED}", "bunny_s1", f"bunny{MED}_s1",
         f"bunny{MED}", "bunny_s1", f"bunny{MED}_s1", "bunny_s1", f"bunny{MED}_s1"])
    assert cli_main(["merge", "--out", str(out), b, "--repeat", b]) == 2  # no =N
    assert cli_main(["merge", "--out", str(out), b, "--repeat", f"{b}=two"]) == 2
    assert cli_main(["merge", "--out", str(out), m, m1]) == 2  # a clash


def test_meshes_train_subset(tmp_path):
    """--train with --test and --validation converts only the named meshes, and each gets
    the clouds it gets in a folder holding only those meshes (its position among them)."""
    full, only = tmp_path / "full", tmp_path / "only"
    full.mkdir()
    only.mkdir()
    meshes = {"a": trimesh.creation.box(), "b": trimesh.creation.icosphere(1),
              "c": trimesh.creation.cylinder(0.5, 1.0), "extra": trimesh.creation.capsule()}
    for stem, mesh in meshes.items():
        mesh.export(full / f"{stem}.ply")
        if stem != "extra":
            mesh.export(only / f"{stem}.ply")
    common = ["--num-points", "200", "--num-pidx", "10", "--seed", "1"]
    assert cli_main(["meshes", "--meshes", str(full), "--out", str(tmp_path / "x"),
                     "--train", "a", "--validation", "b", "--test", "c", *common]) == 0
    assert cli_main(["meshes", "--meshes", str(only), "--out", str(tmp_path / "y"),
                     "--test", "c", "--validation", "b", *common]) == 0
    x, y = tmp_path / "x", tmp_path / "y"
    assert _list(x) == [f"a100k{s}" for s in pcpnet.NOISE_SUFFIXES] == _list(y)
    assert _list(x, pcpnet.VALIDATION_LIST)[0] == "b100k"
    assert json.loads((x / MARKER).read_text())["meshes"] == ["a", "b", "c"]
    assert not list(x.glob("extra*"))
    for name in ("a100k", "b100k" + MED, "c100k_ddist_minmax"):
        assert (x / f"{name}.xyz").read_bytes() == (y / f"{name}.xyz").read_bytes()
    # without --train every other mesh trains (unchanged)
    assert cli_main(["meshes", "--meshes", str(full), "--out", str(tmp_path / "z"),
                     "--validation", "b", "--test", "c", *common]) == 0
    assert json.loads((tmp_path / "z" / MARKER).read_text())["meshes"] == ["a", "b", "c", "extra"]
    assert cli_main(["meshes", "--meshes", str(full), "--out", str(tmp_path / "w"),
                     "--train", "a", "nothere", "--test", "c", *common]) == 2
    assert cli_main(["meshes", "--meshes", str(full), "--out", str(tmp_path / "w"),
                     "--train", "a", *common]) == 2  # --train needs --test
