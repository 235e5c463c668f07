"""Tests of bench/deep_iterative_reference.py's pure-torch stand-ins for the compiled modules
of the 2020 model's code (skipped without torch); with DISE_DIR set to a checkout of
nnaisense/deep-iterative-surface-normal-estimation, also its chunked prediction."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import deep_iterative_reference as dise  # noqa: E402  (bench/deep_iterative_reference.py)


def test_replacements_match_brute_force():
    worst = dise.check_replacements(seed=1)
    assert worst["quat_to_mat"] < 1e-12 and worst["sym3eig_random"] < 1e-9
    assert worst["sym3eig_float32_normal_deg"] < 0.01


def test_the_checks_catch_a_wrong_convention(monkeypatch):
    # A transposed rotation (the inverse quaternion) and flipped eigenvectors must fail.
    right = dise.quat_to_mat
    monkeypatch.setattr(dise, "quat_to_mat", lambda q: right(q).transpose(-1, -2))
    with pytest.raises(AssertionError, match="quat_to_mat"):
        dise.check_replacements()
    monkeypatch.setattr(dise, "quat_to_mat", right)
    solve = dise.sym3eig
    monkeypatch.setattr(dise, "sym3eig", lambda m: (solve(m)[0], -solve(m)[1]))
    with pytest.raises(AssertionError, match="sign"):
        dise.check_replacements()


def test_smallest_eigenvector_is_the_plane_normal():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(64, 3)) * [1.0, 0.5, 1e-3]
    d = pts - pts.mean(0)
    cov = torch.tensor((d.T @ d)[None], dtype=torch.float32)
    n = dise.smallest_eigenvector(dise._Sym3Eig, cov)[0].numpy()
    assert dise.angle_deg(n[None], np.array([[0.0, 0, 1]]))[0] < 0.01


def test_normals_text_reads_back():
    rows = np.array([[0.0, 0.6, 0.8], [1.0, 0.0, 0.0]])
    text = dise.normals_text(rows).decode()
    assert text == "0.000000 0.600000 0.800000\n1.000000 0.000000 0.000000\n"


@pytest.mark.skipif(not os.environ.get("DISE_DIR"), reason="needs DISE_DIR (a checkout)")
def test_chunked_equals_whole_cloud():
    folder = Path(os.environ["DISE_DIR"])
    code = dise.load_checkout(folder)
    net = dise.load_network(code, folder / "trained_models" / "network_k64.pt")
    assert dise.check_chunking(code, net) < 1e-6
