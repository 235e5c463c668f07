"""Writes bench/README.md's tables from the JSON lines under bench/results/.

Each table sits between two markers in bench/README.md::

    <!-- table: NAME -->
    ...                      (written by this script: never edit by hand)
    <!-- /table -->

and is made from one results file by the function `TABLES[NAME]` names. The text around
the tables (what was run, on which machine, when) is the document's own.

    python bench/tables.py            # rewrite the tables in bench/README.md
    python bench/tables.py --check    # exit 1, with a diff, if the file holds other tables
"""

from __future__ import annotations

import argparse
import difflib
import json
import re
import statistics
import sys
from collections.abc import Callable
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
README = HERE / "README.md"
_BLOCK = re.compile(r"(<!-- table: (?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- /table -->)",
                    re.DOTALL)
_CONFIGS = ("paper-single", "paper-multi", "pcpnet-equivalent", "cpu")
_HUGE, _DEFAULT = "huge pages", "glibc default pages"


def _lines(name: str) -> list[dict]:
    """The JSON objects of bench/results/NAME, one per line."""
    with open(RESULTS / name) as f:
        return [json.loads(line) for line in f if line.strip()]


def _table(header: list[str], rows: list[list[str]], align: str) -> str:
    """A markdown table; `align` has one letter per column: l(eft) or r(ight)."""
    rule = ["---:" if a == "r" else "---" for a in align]
    return "\n".join("| " + " | ".join(r) + " |" for r in [header, rule, *rows]) + "\n"


def _rate(value: float) -> str:
    return f"{value:,.0f}" if value >= 1000 else f"{value:.3g}"


def throughput() -> str:
    """`bench/throughput.py --predict-points 100000`: the first two processes (huge pages,
    then glibc's default pages) of 2026-12-21-throughput.jsonl."""
    lines = [d for d in _lines("2026-12-21-throughput.jsonl")
             if d.get("config") in _CONFIGS and "figure" in d]
    pick = {(d["figure"], d["config"], d["pages"]): d for d in reversed(lines)}   # the first
    rows = []
    for figure, what in (("infer_patches_per_s", "inference, patches/s"),
                         ("train_patches_per_s", "train step, patches/s")):
        for config in _CONFIGS:
            cells = [what, f"`{config}`"]
            for pages in (_HUGE, _DEFAULT):
                d = pick[(figure, config, pages)]
                batch = f", batch {d['batch_size']}" if "batch_size" in d else ""
                cells.append(f"{_rate(d['value'])} ({d['fraction_of_floor']:.2f}{batch})")
            rows.append(cells)
    floors = {p: pick[("peak_gflops", "cpu", p)]["value"] for p in (_HUGE, _DEFAULT)}
    rows.append(["float32 floor beside `cpu`, GFLOP/s", "-",
                 *(f"{floors[p]:.0f}" for p in (_HUGE, _DEFAULT))])
    predict = {p: pick[("predict_points_per_s", "cpu", p)] for p in (_HUGE, _DEFAULT)}
    rows.append(["predict 100k points, one scale, the network at every point", "`cpu`",
                 *(f"{predict[p]['seconds_for_100k']:.1f} s, {predict[p]['peak_rss_mb']:.0f} MB"
                   for p in (_HUGE, _DEFAULT))])
    return _table(["figure", "config", "huge pages (fraction of floor)",
                   "glibc's default pages"], rows, "llrr")


def pcpnet() -> str:
    """`bench/pcpnet_reference.py`: PCPNet's code and the pcpnet-equivalent network in one
    process, the medians of three rounds (2026-12-21-pcpnet-one-process.jsonl)."""
    lines = [d for d in _lines("2026-12-21-pcpnet-one-process.jsonl") if "round" in d]
    rows = []
    for tunables, label in (("", "glibc's default pages (as PCPNet runs)"),
                            ("glibc.malloc.hugetlb=1", "huge pages")):
        cells = [label]
        mine = [d for d in lines if d["glibc_tunables"] == tunables]
        for kind in ("train", "infer"):
            of = lambda fig, mine=mine: [d["value"] for d in mine  # noqa: E731
                                         if d["figure"] == fig]
            ours = statistics.median(of(f"jax_{kind}_patches_per_s"))
            theirs = statistics.median(of(f"pcpnet_{kind}_patches_per_s"))
            ratios = of(f"x_pcpnet_{kind}")
            cells.append(f"{ours:.1f} / {theirs:.1f} = **{ours / theirs:.2f}x** "
                         f"(rounds {min(ratios):.2f}-{max(ratios):.2f})")
        rows.append(cells)
    return _table(["both with", "train step, batch 64: jaxnormals / PCPNet, patches/s",
                   "inference: jaxnormals (256/8) / PCPNet (batch 64)"], rows, "lrr")


def network_dtype() -> str:
    """`bench/network_dtype.py --rounds 3`: the shipped network alone, the median of three
    rounds per dtype and batch (2026-12-21-network-dtype.jsonl)."""
    lines = [d for d in _lines("2026-12-21-network-dtype.jsonl") if "round" in d]
    rows = []
    for batch in sorted({d["batch"] for d in lines}):
        rate = {dt: [d["patches_per_s"] for d in lines if d["batch"] == batch
                     and d["dtype"] == dt] for dt in ("float32", "bfloat16")}
        f32, bf16 = (statistics.median(rate[dt]) for dt in ("float32", "bfloat16"))
        rows.append([str(batch), f"{f32:,.0f} ({min(rate['float32']):,}-"
                     f"{max(rate['float32']):,})", f"{bf16:,.0f} ({min(rate['bfloat16']):,}-"
                     f"{max(rate['bfloat16']):,})", f"{bf16 / f32:.2f}x"])
    return _table(["batch", "float32, patches/s (rounds)", "bfloat16 (rounds)",
                   "bf16 / float32"], rows, "rrrr")


def _shares(summary: list[str]) -> str:
    text = " ".join(summary)
    fast = re.search(r"fast path on ([\d.]+)%", text)
    shared = re.search(r"shared tier on ([\d.]+)%", text)
    return f"{fast.group(1) if fast else '-'}% / {shared.group(1) if shared else '-'}%"


def end_to_end() -> str:
    """`bench/predict_end_to_end.py`: the shipped defaults through `jaxnormals predict` on
    the bunny (2026-12-21-end-to-end.jsonl; the 10M cloud: the last line of
    2026-12-20-noisy-10m.jsonl)."""
    runs = [(d, "2026-12-21") for d in _lines("2026-12-21-end-to-end.jsonl") if "bench" in d]
    runs.append((_lines("2026-12-20-noisy-10m.jsonl")[-1], "2026-12-20"))
    rows = []
    for d, date in runs:
        cloud = f"{d['points']:,} points, " + (f"noise {d['noise']:g}" if d["noise"]
                                               else "clean")
        rmse = f"{d['fast_rmse_deg']:.2f}"
        if "full_rmse_deg" in d:
            rmse += f" (network everywhere {d['full_rmse_deg']:.2f})"
        rows.append([cloud, date, f"{d['wall_s']:.1f} s", f"{d['points_per_s']:,}",
                     f"{d['peak_rss_mb']:,} MB", f"{d['user_s'] + d['system_s']:,.0f} s",
                     _shares(d["summary"]), rmse])
    return _table(["cloud", "date", "wall", "points/s", "peak RSS", "CPU (user + sys)",
                   "flat PCA / shared", "RMSE, degrees (5,000 points)"], rows, "llrrrrrl")


def picture() -> str:
    """`bench/picture.py`: `plots.cloud_picture` on large clouds (2026-12-22-picture.jsonl)."""
    rows = [[f"{d['points']:,}", f"{d['drawn']:,}", f"{d['seconds']:.1f} s",
             f"{d['peak_traced_mb']:,} MB", f"{d['png_kb']:,} kB"]
            for d in _lines("2026-12-22-picture.jsonl") if d.get("bench") == "picture"]
    return _table(["cloud points", "drawn", "time (first call)", "peak memory while drawing",
                   "PNG"], rows, "rrrrr")


TABLES: dict[str, Callable[[], str]] = {
    "throughput": throughput,
    "pcpnet": pcpnet,
    "network-dtype": network_dtype,
    "end-to-end": end_to_end,
    "picture": picture,
}


def render(text: str) -> str:
    """`text` (bench/README.md's) with every marked table rewritten from its results file.

    Raises:
      KeyError: a marker names no table of TABLES.
    """
    return _BLOCK.sub(lambda m: m.group(1) + TABLES[m.group("name")]() + m.group(4), text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true",
                        help="compare instead of writing; exit 1 when the tables differ")
    parser.add_argument("--readme", type=Path, default=README, help="the document")
    args = parser.parse_args(argv)
    text = args.readme.read_text()
    new = render(text)
    if args.check:
        if new != text:
            sys.stdout.writelines(difflib.unified_diff(
                text.splitlines(keepends=True), new.splitlines(keepends=True),
                str(args.readme), "from bench/results"))
            return 1
        return 0
    args.readme.write_text(new)
    return 0


if __name__ == "__main__":
    sys.exit(main())
