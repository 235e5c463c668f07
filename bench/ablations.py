"""The paper's ablations and the weighted-fit head, each trained with several seeds and
scored on a VALIDATION list, as one table with the spread over seeds.

    python bench/ablations.py --data data/varied --config configs/cpu.py --scales 0.03,0.04 \\
        --seeds 0,1 --out runs/ablations --set model.neighbourhood=knn ...
    python bench/ablations.py --tiny --out /tmp/ablations   # every variant in minutes

Variants (``--variants``, default all), each the base config (``--config``, ``--scales``,
``--set``) with one change:

- ``base``: as given (with two or more scales, the gate's selection).
- ``no-plane``: the plane constraint off (no classifier: ``model.plane_classifier=false``).
- ``scale-R``, one per scale: the single-scale model at radius R (its neighbour count and
  LPFC threshold kept), against the gate.
- ``bbox`` (a knn base only): the paper's patches instead of knn ones, balls of radius R
  times the bounding-box diagonal at each scale R (``model.neighbourhood=bbox``).
- ``fit``: ``model.normal_head=weighted_fit`` (the classifier's weighted plane).
- ``fit-residual``: the same plus ``model.fit_residual=true``.
- ``fit-no-plane``: ``fit`` with ``train.plane_loss_weight=0`` (the fit's weights learned
  from the normal loss alone).

Each run goes to ``OUT/<variant>/seed-<s>`` and is resumable: a finished run (its
``ablation.json``) is scored again only with ``--rescore``, an interrupted one resumes from
its last checkpoint. A run is scored with its best checkpoint (by the loop's own
validation) on the validation list (``--testset``, default the config's ``data.val_list``;
never a test list) at ``--points`` ``.pidx`` points per cloud (0: all), as the mean over
clouds of the angle RMSE in degrees. ``OUT/ablations.md`` and ``OUT/ablations.json`` hold
the table: per variant the per-seed values, their mean, standard deviation (ddof 1) and
range, and the change of the mean against ``base``. With ``--filter K`` each knn run is also
scored after the shipped neighbour filter (a ``+ filter`` row), and with ``--view K`` as well
after the denoised view of K-point planes and then the filter (a ``+ view + filter`` row: what
the shipped pipeline gives at the scored points).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from jaxnormals import config as cfg
from jaxnormals.errors import ConfigError

HERE = Path(__file__).resolve().parent

FIXED_VARIANTS = ("base", "no-plane", "fit", "fit-residual", "fit-no-plane")
FILTERED = " + filter"  # the suffix of a variant's row scored with the neighbour filter
VIEWED = " + view + filter"  # ... with the denoised view, then the filter (the pipeline's order)


def variant_names(config: cfg.Config) -> list[str]:
    """Every variant of `config`: the fixed ones, one single-scale model per scale (with
    two or more scales), and ``bbox`` for a knn config."""
    scales = config.model.scales
    singles = [f"scale-{s:g}" for s in scales] if len(scales) > 1 else []
    balls = ["bbox"] if config.model.neighbourhood == "knn" else []
    return [FIXED_VARIANTS[0], FIXED_VARIANTS[1], *singles, *balls, *FIXED_VARIANTS[2:]]


def variant_config(config: cfg.Config, name: str) -> cfg.Config:
    """`config` with the one change of variant `name` (see the module docstring)."""
    m, t, d = config.model, config.train, config.data
    if name == "base":
        return config
    if name == "no-plane":
        if m.normal_head != "regress":
            raise ConfigError("variant no-plane: the base config must use the regression head "
                              "(a fit needs the classifier; see fit-no-plane)")
        pooling = "max" if m.pooling == "plane_weighted" else m.pooling
        model = dataclasses.replace(m, plane_classifier=False, pooling=pooling)
        return dataclasses.replace(config, model=model)
    if name.startswith("scale-"):
        labels = [f"scale-{s:g}" for s in m.scales]
        if name not in labels or len(m.scales) < 2:
            raise ConfigError(f"variant {name}: not one of the config's scales {m.scales}")
        index = labels.index(name)
        neighbours = (m.neighbours[index],) if m.neighbours else ()
        thetas = cfg.thetas_of(config)[index:index + 1]
        model = dataclasses.replace(m, scales=(m.scales[index],), neighbours=neighbours)
        return dataclasses.replace(config, model=model,
                                   data=dataclasses.replace(d, thetas=thetas))
    if name == "bbox":
        if m.neighbourhood != "knn":
            raise ConfigError(f"variant bbox: the base config's patches must be knn ones, "
                              f"not {m.neighbourhood!r}")
        model = dataclasses.replace(m, neighbourhood="bbox", neighbours=())
        return dataclasses.replace(config, model=model)
    fit = dataclasses.replace(m, normal_head="weighted_fit", plane_classifier=True)
    if name == "fit":
        return dataclasses.replace(config, model=fit)
    if name == "fit-residual":
        return dataclasses.replace(config, model=dataclasses.replace(fit, fit_residual=True))
    if name == "fit-no-plane":
        return dataclasses.replace(config, model=fit,
                                   train=dataclasses.replace(t, plane_loss_weight=0.0))
    raise ConfigError(f"unknown variant {name!r}; known: {variant_names(config)}")


def score(workdir: Path, data_dir: Path, list_file: str, *, points: int, filter_k: int = 0,
          filter_angle: float = 25.0, view_k: int = 0
          ) -> tuple[dict[str, float], dict[str, float] | None, dict[str, float] | None]:
    """Per-cloud angle RMSE (degrees) of a run's best checkpoint at the first `points`
    ``.pidx`` points (0: all) of each cloud of `list_file`; with `filter_k` > 0 (a knn
    model) the same after the neighbour filter of `filter_k` neighbours at `filter_angle`
    degrees (else None); and with `view_k` > 0 as well, the same with the denoised view of
    `view_k`-point planes (`denoising.with_view`, the model's threshold) before the filter
    (else None)."""
    from scipy.spatial import cKDTree

    from jaxnormals.datasets import pcpnet
    from jaxnormals.inference import denoising, filtering, load_model, run_network
    from jaxnormals.metrics import rmse_deg

    model = load_model(workdir)
    filtered = filter_k > 0 and model.config.model.neighbourhood == "knn"
    viewed = filtered and view_k > 0
    values, values_filtered, values_viewed = {}, {}, {}
    for cloud in pcpnet.load_split(data_dir, list_file):
        query = cloud.pidx if cloud.pidx is not None else np.arange(len(cloud.points))
        query = query[:points] if points > 0 else query
        if not filtered:
            pred = run_network(model, cloud.points, query, name=cloud.name)
            values[cloud.name] = rmse_deg(pred.normals, cloud.normals[query])
            continue
        # A knn patch depends on (seed, its centre) alone: the network's normals at `query`
        # are the same in the widened query.
        tree = cKDTree(cloud.points)
        around = filtering.neighbour_rows(tree, cloud.points, query, filter_k)
        wide = np.union1d(query, around.ravel())
        sampler = model.sampler(cloud.points, name=cloud.name)
        pred = run_network(model, cloud.points, wide, name=cloud.name, sampler=sampler)
        at = np.searchsorted(wide, query)
        values[cloud.name] = rmse_deg(pred.normals[at], cloud.normals[query])
        weight = filtering.filter_weight(pred.scale_weights)
        fields = {"filtered": (values_filtered, pred.normals)}
        if viewed:
            with_view, _ = denoising.with_view(
                model, sampler, wide, pred.normals, weight,
                dataclasses.replace(model.config.inference, denoise_neighbours=view_k),
                name=cloud.name)
            fields["viewed"] = (values_viewed, with_view)
        for out, field in fields.values():
            normals, complete = filtering.filter_query(tree, cloud.points, wide, field, weight,
                                                       filter_k, filter_angle)
            assert complete[at].all()  # every scored point has its neighbours in `wide`
            out[cloud.name] = rmse_deg(normals[at], cloud.normals[query])
    return (values, values_filtered if filtered else None,
            values_viewed if viewed else None)


def run_one(config: cfg.Config, workdir: Path, data_dir: Path, list_file: str, *,
            points: int, rescore: bool, filter_k: int = 0, filter_angle: float = 25.0,
            view_k: int = 0) -> dict:
    """Trains (or resumes, or skips) one run and scores it; the record is saved beside it
    (a finished run asked for a filter or view score it lacks is scored again)."""
    from jaxnormals import checkpoints
    from jaxnormals.training import train_and_evaluate

    record_path = workdir / "ablation.json"
    record = json.loads(record_path.read_text()) if record_path.is_file() else {}
    wants_filter = filter_k > 0 and config.model.neighbourhood == "knn"
    wants_view = wants_filter and view_k > 0
    if "mean" in record and not rescore and (
            not wants_filter or record.get("filter") == [filter_k, filter_angle]) and (
            not wants_view or record.get("view") == view_k):
        return record
    if "train_wall_s" not in record:
        resume = bool(checkpoints.complete_steps(checkpoints.RunPaths(workdir).last))
        start = time.perf_counter()
        summary = train_and_evaluate(config, workdir, resume=resume, progress=False)
        record = {"train_wall_s": round(time.perf_counter() - start, 1),
                  "steps": summary["steps"], "best_loop_val_rmse": summary["best_val_rmse"]}
    start = time.perf_counter()
    per_cloud, per_cloud_filtered, per_cloud_viewed = score(
        workdir, data_dir, list_file, points=points, filter_k=filter_k,
        filter_angle=filter_angle, view_k=view_k)
    record.update(per_cloud=per_cloud, mean=float(np.mean(list(per_cloud.values()))),
                  score_wall_s=round(time.perf_counter() - start, 1), list=list_file,
                  points=points)
    if per_cloud_filtered is not None:
        record.update(filter=[filter_k, filter_angle], per_cloud_filtered=per_cloud_filtered,
                      mean_filtered=float(np.mean(list(per_cloud_filtered.values()))))
    if per_cloud_viewed is not None:
        record.update(view=view_k, per_cloud_viewed=per_cloud_viewed,
                      mean_viewed=float(np.mean(list(per_cloud_viewed.values()))))
    record_path.write_text(json.dumps(record, indent=1) + "\n")
    return record


def table(results: dict[str, dict[int, dict]]) -> tuple[str, dict]:
    """The markdown table and its JSON: per variant the seeds' means and their spread."""
    seeds = sorted({s for runs in results.values() for s in runs})
    base = results.get("base")
    base_mean = float(np.mean([r["mean"] for r in base.values()])) if base else None
    header = ("| variant | " + " | ".join(f"seed {s}" for s in seeds)
              + " | mean | sd | range | vs base |")
    lines = [header, "|---|" + "---:|" * (len(seeds) + 4)]
    summary = {}
    for name, runs in results.items():
        values = np.array([runs[s]["mean"] for s in seeds if s in runs])
        sd = float(np.std(values, ddof=1)) if values.size > 1 else float("nan")
        mean = float(values.mean())
        change = (mean / base_mean - 1) * 100 if base_mean else float("nan")
        summary[name] = {"seeds": {str(s): runs[s]["mean"] for s in runs}, "mean": mean,
                         "sd": sd, "range": float(values.max() - values.min()),
                         "vs_base_percent": change,
                         "train_wall_s": {str(s): runs[s].get("train_wall_s") for s in runs}}
        cells = [f"{runs[s]['mean']:.2f}" if s in runs else "-" for s in seeds]
        lines.append(f"| {name} | " + " | ".join(cells)
                     + f" | {mean:.2f} | {sd:.2f} | {values.max() - values.min():.2f} | "
                     + f"{change:+.1f}% |")
    return "\n".join(lines) + "\n", summary


def tiny_setup(out: Path) -> list[str]:
    """`--tiny`: the built-in dataset at 2,000 points (100 evaluated each) under OUT, and the
    overrides of a short run (configs/tiny.py at two scales, 8 steps)."""
    from jaxnormals.datasets.builtin import ensure_builtin

    data = ensure_builtin(out / "data", num_points=2000, num_pidx=100, progress=False)
    return [f"data.data_dir={data}", "model.scales=0.03,0.05", "train.epochs=1",
            "train.max_steps=8", "data.patches_per_shape=4", "data.val_points_per_cloud=20"]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default=str(HERE.parent / "configs" / "cpu.py"))
    p.add_argument("--data", help="PCPNet-layout folder with the training and validation lists")
    p.add_argument("--scales", help="comma-separated radii (shorthand of --set model.scales)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="an override of every variant's config (repeatable)")
    p.add_argument("--seeds", default="0,1", help="comma-separated train.seed values (>= 2)")
    p.add_argument("--variants", help="comma-separated subset of the variants (default all)")
    p.add_argument("--testset", help="the validation list to score on (default: the "
                   "config's data.val_list)")
    p.add_argument("--points", type=int, default=0,
                   help=".pidx points per validation cloud to score (0: all)")
    p.add_argument("--out", type=Path, required=True, help="folder of the runs and the table")
    p.add_argument("--rescore", action="store_true", help="score finished runs again")
    p.add_argument("--filter", type=int, default=0, metavar="K",
                   help="also score knn runs with the neighbour filter of K neighbours "
                   "(the shipped model's 12; 0: off)")
    p.add_argument("--filter-angle", type=float, default=25.0,
                   help="the filter's angle in degrees (the shipped model's 25)")
    p.add_argument("--view", type=int, default=0, metavar="K",
                   help="with --filter, also score knn runs with the denoised view of "
                   "K-point planes before the filter (the shipped model's 64; 0: off)")
    p.add_argument("--tiny", action="store_true", help="configs/tiny.py on a 2,000-point "
                   "built-in dataset: proves the script in minutes (not a measurement)")
    args = p.parse_args(argv)

    overrides = []
    if args.tiny:
        args.config = str(HERE.parent / "configs" / "tiny.py")
        overrides = tiny_setup(args.out)
    if args.data:
        overrides.append(f"data.data_dir={args.data}")
    if args.scales:
        overrides.append(f"model.scales={args.scales}")
    config = cfg.override(cfg.load_preset(args.config), overrides + args.set)
    if config.data.data_dir is None:
        raise ConfigError("--data: give the PCPNet-layout folder to train and validate on")
    data_dir = Path(config.data.data_dir)
    list_file = args.testset or config.data.val_list
    if list_file == config.data.test_list or list_file.startswith("testset"):
        raise ConfigError(f"--testset {list_file}: ablations are chosen on validation; a "
                          f"test list is looked at once, at the end, by evaluate.py")
    if args.filter < 0 or not 0 < args.filter_angle < 90:
        raise ConfigError(f"--filter {args.filter} --filter-angle {args.filter_angle}: give "
                          f"K >= 0 neighbours and an angle in (0, 90) degrees")
    if args.view < 0 or (args.view and not args.filter):
        raise ConfigError(f"--view {args.view}: give K >= 0 points, and --filter with it (the "
                          f"view's row is the pipeline's order: view, then filter)")
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    if len(seeds) < 2 or len(set(seeds)) != len(seeds):
        raise ConfigError(f"--seeds {args.seeds}: give at least two distinct seeds")
    names = args.variants.split(",") if args.variants else variant_names(config)
    configs = {name: variant_config(config, name.strip()) for name in names}
    for c in configs.values():
        cfg.validate(c)

    results: dict[str, dict[int, dict]] = {}
    for name, vc in configs.items():
        for seed in seeds:
            run = dataclasses.replace(vc, name=f"ablation-{name}",
                                      train=dataclasses.replace(vc.train, seed=seed))
            record = run_one(run, args.out / name / f"seed-{seed}", data_dir, list_file,
                             points=args.points, rescore=args.rescore, filter_k=args.filter,
                             filter_angle=args.filter_angle, view_k=args.view)
            results.setdefault(name, {})[seed] = record
            for key, suffix in (("mean_filtered", FILTERED), ("mean_viewed", VIEWED)):
                if key in record:
                    results.setdefault(name + suffix, {})[seed] = {
                        "mean": record[key], "train_wall_s": record.get("train_wall_s")}
            print(json.dumps({"variant": name, "seed": seed, "mean": round(record["mean"], 3),
                              "mean_filtered": record.get("mean_filtered"),
                              "mean_viewed": record.get("mean_viewed"),
                              "train_wall_s": record.get("train_wall_s")}), flush=True)
    markdown, summary = table(results)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "ablations.md").write_text(
        f"Validation ({list_file}, {args.points or 'all'} points per cloud), mean over "
        f"clouds of the angle RMSE in degrees; base config {args.config} with "
        f"{overrides + args.set}"
        + (f"; rows '{FILTERED.strip()}': the same runs with the neighbour filter of "
           f"{args.filter} neighbours at {args.filter_angle:g} degrees" if args.filter else "")
        + (f"; rows '{VIEWED.strip()}': the same with the denoised view of {args.view}-point "
           f"planes before the filter" if args.view else "")
        + ".\n\n" + markdown)
    (args.out / "ablations.json").write_text(json.dumps(
        {"config": args.config, "overrides": overrides + args.set, "list": list_file,
         "points": args.points, "variants": summary}, indent=1) + "\n")
    print(markdown, end="")


if __name__ == "__main__":
    main()
