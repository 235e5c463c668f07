"""Normals of "Deep Iterative Surface Normal Estimation" (Lenssen et al., CVPR 2020) on a
PCPNet-layout folder, from its published weights, for ``evaluate.py --normals``.

The model's code and weights come from a checkout of
https://github.com/nnaisense/deep-iterative-surface-normal-estimation (not shipped here: pass
its folder). Each listed cloud is run as its ``normals_pcpnetdata_eval.py`` runs a test cloud:
``torch_geometric.transforms.NormalizeScale``; the noise scale ``stddev`` from its
``utils.radius.radius_graph`` at 16 neighbours; the ``k``-neighbour graph (radius cap 0.5,
self included, missing neighbours as self loops); iteration 0 the plain PCA of
``utils.covariance.compute_cov_matrices_dense``; then ``--iterations`` rounds of its
``networks.gnn.GNNFixedK`` re-weighting and the weighted least-squares plane of
``compute_weighted_cov_matrices_dense``, every point's normal and weights updated together
after each round. The README's settings are the defaults: ``network_k64.pt``, k = 64,
4 iterations. It writes ``OUT/<shape>.normals``, one "nx ny nz" row per point of the cloud
(as its ``--results_path`` does), and prints one JSON line per cloud (points, seconds, and
with ground truth the angle RMSE at the ``.pidx`` points after iteration 0 and after the
last; the protocol's figures come from ``evaluate.py --normals NAME=OUT``).

The original runs on CUDA with compiled extensions; here every operation runs in PyTorch on
the CPU. Needs ``torch`` and ``torch_geometric`` (pure Python; ``pip install torch
torch_geometric``). The compiled modules it imports are replaced, in ``sys.modules`` and
before its code is imported, by the pure-torch REPLACEMENTS below (``--self-check`` tests
them against brute force):

- ``torch_sym3eig.Sym3Eig``: its closed-form 3x3 eigen-solver, ported operation for operation
  (eigenvalues by the trigonometric formula, each eigenvector the largest cross product of two
  rows of ``A - lambda I``), so the eigenvectors' signs, which the network's point-pair
  features see, are the original's;
- ``utils.quaternion.QuatToMat``: its CUDA kernel's quaternion (w, x, y, z) to matrix;
- ``torch_scatter.scatter_add`` / ``scatter_mean`` (imported, but used only by code paths the
  fixed-k model does not take) along dimension 0.

The neighbour search is the checkout's own (``utils/radius.py`` uses SciPy's cKDTree), so
``torch_cluster`` is not needed. Clouds are processed in spatially coherent chunks of at most
``--max-edges`` graph edges (the points of a chunk, their neighbours, and self loops for the
neighbours' own rows, which are discarded): the result is the whole-cloud computation's.

Usage: ``python bench/deep_iterative_reference.py --dise-dir PATH --data DIR --testset LIST
--out OUT [--model network_k64.pt] [--k 64] [--iterations 4] [--threads N] [--recompute]``;
``--self-check`` runs the replacement checks (and, with ``--dise-dir``, chunked against
whole-cloud on a small cloud) and exits.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import types
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from sampler import machine  # noqa: E402  (bench/sampler.py)

REPO = "nnaisense/deep-iterative-surface-normal-estimation"
#: The eval script's neighbourhood radius cap, in NormalizeScale's units (max |coordinate| 1).
RADIUS = 0.5
#: Neighbours of the graph that sets the features' scale (``stddev``) in the eval script.
STDDEV_NEIGHBOURS = 16


# ----------------------------------------------------------------------------------------
# REPLACEMENTS for the compiled modules (pure torch; checked by check_replacements)
# ----------------------------------------------------------------------------------------

def sym3eig(matrices):
    """REPLACEMENT of ``torch_sym3eig.Sym3Eig.apply``: eigenpairs of symmetric 3x3 matrices.

    The operations of its kernel (pytorch_sym3eig ``cuda/sym3eig_kernel.cu``), vectorised:
    the input symmetrised; eigenvalues ``q + 2p cos(phi)``, ``3q - l0 - l2``,
    ``q + 2p cos(phi + 2 pi / 3)`` (the diagonal when the off-diagonal is 0); eigenvector i the
    normalised cross product, of the three of rows of ``A - l_i I`` taken in pairs, with the
    largest norm (the first on ties).

    Args:
      matrices: (B, 3, 3) float tensor.

    Returns:
      (eigenvalues (B, 3), eigenvectors (B, 3, 3) with eigenvector i in column i).
    """
    import torch

    a = (matrices + matrices.transpose(1, 2)) / 2
    x11, x12, x13 = a[:, 0, 0], a[:, 0, 1], a[:, 0, 2]
    x22, x23, x33 = a[:, 1, 1], a[:, 1, 2], a[:, 2, 2]
    p1 = x12 * x12 + x13 * x13 + x23 * x23
    q = (x11 + x22 + x33) / 3.0
    p = torch.sqrt(((x11 - q) ** 2 + (x22 - q) ** 2 + (x33 - q) ** 2 + 2 * p1) / 6.0)
    safe = torch.where(p1 == 0, torch.ones_like(p), p)
    b = (a - q.view(-1, 1, 1) * torch.eye(3, dtype=a.dtype)) / safe.view(-1, 1, 1)
    b11, b12, b13 = b[:, 0, 0], b[:, 0, 1], b[:, 0, 2]
    b21, b22, b23 = b[:, 1, 0], b[:, 1, 1], b[:, 1, 2]
    b31, b32, b33 = b[:, 2, 0], b[:, 2, 1], b[:, 2, 2]
    r = (b11 * b22 * b33 + b12 * b23 * b31 + b13 * b21 * b32
         - b13 * b22 * b31 - b12 * b21 * b33 - b11 * b23 * b32) / 2.0  # det(b) / 2, as written
    phi = torch.where(r <= -1, torch.full_like(r, math.pi / 3.0),
                      torch.where(r >= 1, torch.zeros_like(r),
                                  torch.acos(r.clamp(-1, 1)) / 3.0))
    l0 = q + 2 * p * torch.cos(phi)
    l2 = q + 2 * p * torch.cos(phi + 2 * math.pi / 3)
    values = torch.stack([l0, 3 * q - l0 - l2, l2], dim=1)
    values = torch.where((p1 == 0).view(-1, 1), torch.stack([x11, x22, x33], dim=1), values)
    shifted = a.unsqueeze(1) - values.view(-1, 3, 1, 1) * torch.eye(3, dtype=a.dtype)
    rows = shifted.unbind(2)  # three (B, 3, 3) row stacks, one per eigenvalue
    crosses = torch.stack([torch.linalg.cross(rows[0], rows[1]),
                           torch.linalg.cross(rows[0], rows[2]),
                           torch.linalg.cross(rows[1], rows[2])], dim=2)  # (B, 3, 3 pairs, 3)
    norms = (crosses * crosses).sum(-1)
    best = torch.zeros_like(norms[..., 0], dtype=torch.long)
    top = norms[..., 0]
    for pair in (1, 2):  # strict '>' as the kernel: the first pair on ties
        better = norms[..., pair] > top
        best = torch.where(better, torch.full_like(best, pair), best)
        top = torch.where(better, norms[..., pair], top)
    chosen = crosses.gather(2, best.view(*best.shape, 1, 1).expand(-1, -1, 1, 3)).squeeze(2)
    vectors = chosen / torch.sqrt(top).unsqueeze(-1)  # (B, eigenvalue, 3)
    return values, vectors.transpose(1, 2)


def quat_to_mat(quat):
    """REPLACEMENT of ``utils.quaternion.QuatToMat.apply`` (its CUDA kernel's forward).

    Args:
      quat: (B, 4) float tensor (w, x, y, z), unit length.

    Returns:
      (B, 3, 3) rotation matrices.
    """
    import torch

    w, x, y, z = quat.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        dim=-1).view(*quat.shape[:-1], 3, 3)


def scatter_add(src, index, dim: int = 0, out=None, dim_size: int | None = None):
    """REPLACEMENT of ``torch_scatter.scatter_add`` along dimension 0: out[index[e]] += src[e]."""
    import torch

    if dim != 0 or out is not None:
        raise NotImplementedError("the replacement scatter_add supports dim=0, out=None only")
    size = int(index.max()) + 1 if dim_size is None else int(dim_size)
    return torch.zeros((size, *src.shape[1:]), dtype=src.dtype).index_add_(0, index, src)


def scatter_mean(src, index, dim: int = 0, out=None, dim_size: int | None = None):
    """REPLACEMENT of ``torch_scatter.scatter_mean`` along dimension 0 (0 for empty slots)."""
    import torch

    total = scatter_add(src, index, dim, out, dim_size)
    count = torch.zeros(total.shape[0], dtype=src.dtype).index_add_(
        0, index, torch.ones(index.shape[0], dtype=src.dtype))
    return total / count.clamp(min=1).view(-1, *([1] * (src.dim() - 1)))


class _Sym3Eig:
    """Stands in for ``torch_sym3eig.Sym3Eig`` (forward only)."""

    apply = staticmethod(sym3eig)


class _QuatToMat:
    """Stands in for ``utils.quaternion.QuatToMat`` (forward only)."""

    apply = staticmethod(quat_to_mat)


def check_replacements(*, seed: int = 0) -> dict[str, float]:
    """The replacements against brute force; raises AssertionError on a mismatch.

    - sym3eig: per matrix, NumPy's ``eigh`` in float64 (eigenvalues; each eigenvector up to
      sign; ``A v = l v``), and the sign: each eigenvector a positive multiple of the largest
      pairwise cross product of the rows of ``A - l I``, found by a plain loop; on random,
      nearly flat (covariance of a noisy plane) and diagonal matrices.
    - quat_to_mat: SciPy's ``Rotation.from_quat`` (scalar last) on random unit quaternions.
    - scatter_add / scatter_mean: Python loops over the edges.

    Returns:
      The largest deviation of each check.
    """
    import torch
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    worst: dict[str, float] = {}
    m = rng.normal(size=(200, 3, 3))
    random = m + m.transpose(0, 2, 1)
    flat = []
    for _ in range(200):  # covariances of noisy planar neighbourhoods, as PCA sees them
        pts = rng.normal(size=(65, 3)) * [1.0, 0.7, 0.01]
        pts = pts @ Rotation.random(random_state=rng.integers(1 << 31)).as_matrix().T
        d = pts - pts.mean(0)
        flat.append(d.T @ d)
    diag = np.stack([np.diag(rng.uniform(0.1, 2.0, 3)) for _ in range(20)])
    for label, mats, dtype, tol in (("random", random, torch.float64, 1e-9),
                                    ("flat", np.stack(flat), torch.float64, 1e-9),
                                    ("flat32", np.stack(flat), torch.float32, 2e-3),
                                    ("diagonal", diag, torch.float64, 1e-12)):
        values, vectors = (t.double().numpy() for t in sym3eig(torch.tensor(mats, dtype=dtype)))
        err_val = err_vec = err_res = 0.0
        for a, lam, vec in zip(mats, values, vectors, strict=True):
            ref_val, ref_vec = np.linalg.eigh(a)
            scale = np.abs(ref_val).max()
            err_val = max(err_val, np.abs(np.sort(lam) - ref_val).max() / scale)
            for i in range(3):
                v = vec[:, i]
                j = int(np.argmin(np.abs(ref_val - lam[i])))
                err_vec = max(err_vec, 1 - abs(float(v @ ref_vec[:, j])))
                err_res = max(err_res, np.linalg.norm(a @ v - lam[i] * v) / scale)
                r = a - lam[i] * np.eye(3)
                pairs = [np.cross(r[0], r[1]), np.cross(r[0], r[2]), np.cross(r[1], r[2])]
                best = pairs[0]
                for c in pairs[1:]:
                    if c @ c > best @ best:
                        best = c
                assert best @ v > 0, f"sym3eig {label}: eigenvector sign differs from the kernel"
        assert err_val < tol and err_res < 10 * tol and err_vec < max(tol, 1e-6) * 10, \
            f"sym3eig {label}: eigenvalues {err_val:.2e}, vectors {err_vec:.2e}, A v - l v " \
            f"{err_res:.2e}"
        worst[f"sym3eig_{label}"] = float(max(err_val, err_vec, err_res))
    # Only the smallest eigenvector matters to the model: on nearly flat float32 covariances
    # it must be the plane's normal.
    values, vectors = sym3eig(torch.tensor(np.stack(flat), dtype=torch.float32))
    small = vectors.gather(2, values.abs().argmin(1).view(-1, 1, 1).expand(-1, 3, 1))[..., 0]
    ref = np.stack([np.linalg.eigh(a)[1][:, 0] for a in flat])
    angle = angle_deg(small.numpy(), ref)
    assert angle.max() < 0.01, f"sym3eig float32: smallest eigenvector off by {angle.max()} deg"
    worst["sym3eig_float32_normal_deg"] = float(angle.max())

    q = rng.normal(size=(500, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    got = quat_to_mat(torch.tensor(q)).numpy()
    want = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()
    worst["quat_to_mat"] = float(np.abs(got - want).max())
    assert worst["quat_to_mat"] < 1e-12, f"quat_to_mat: {worst['quat_to_mat']:.2e}"

    index = rng.integers(0, 7, 300)
    index[:3] = [0, 2, 5]
    src = rng.normal(size=(300, 3, 2))
    add_ref = np.zeros((9, 3, 2))
    cnt = np.zeros(9)
    for e, i in enumerate(index):
        add_ref[i] += src[e]
        cnt[i] += 1
    mean_ref = np.where(cnt[:, None, None] > 0, add_ref / np.maximum(cnt, 1)[:, None, None], 0)
    ti, ts = torch.tensor(index), torch.tensor(src)
    worst["scatter_add"] = float(np.abs(scatter_add(ts, ti, dim_size=9).numpy() - add_ref).max())
    worst["scatter_mean"] = float(np.abs(scatter_mean(ts, ti, 0, dim_size=9).numpy()
                                         - mean_ref).max())
    assert worst["scatter_add"] < 1e-12 and worst["scatter_mean"] < 1e-12, worst
    return worst


# ----------------------------------------------------------------------------------------
# The checkout
# ----------------------------------------------------------------------------------------

def load_checkout(folder: Path) -> types.SimpleNamespace:
    """The checkout's modules, imported with the REPLACEMENTS in place.

    Returns:
      namespace with ``gnn`` (networks/gnn.py), ``covariance``, ``radius`` (utils/) and
      ``NormalEstimation`` (the eval script's module: ``stepWeights``, one iteration per call).

    Raises:
      SystemExit: not a checkout of the repository, or torch / torch_geometric missing.
    """
    try:
        import torch
        import torch_geometric  # noqa: F401  (before the torch_scatter stand-in: it probes it)
    except ImportError as exc:
        raise SystemExit(f"error: bench/deep_iterative_reference.py needs torch and "
                         f"torch_geometric ({exc}; pip install torch torch_geometric)") from None
    files = ("networks/gnn.py", "utils/covariance.py", "utils/radius.py", "utils/prf.py",
             "utils/quaternion.py")
    missing = [f for f in files if not (folder / f).is_file()]
    if missing:
        raise SystemExit(f"error: {folder}: no {missing[0]} here (a checkout of "
                         f"https://github.com/{REPO} is expected)")
    for name, attrs in (("torch_scatter", {"scatter_add": scatter_add,
                                           "scatter_mean": scatter_mean}),
                        ("torch_sym3eig", {"Sym3Eig": _Sym3Eig})):
        try:
            __import__(name)
            print(f"note: using the installed {name}", file=sys.stderr)
        except ImportError:
            sys.modules[name] = types.SimpleNamespace(**attrs, __name__=name)
    sys.path.insert(0, str(folder))
    import networks.gnn as gnn
    import utils.covariance as covariance
    import utils.radius as radius
    from torch_sym3eig import Sym3Eig

    for mod in (gnn, covariance, radius):
        if not str(Path(mod.__file__).resolve()).startswith(str(folder.resolve())):
            raise SystemExit(f"error: imported {mod.__name__} from {mod.__file__}, not from "
                             f"{folder} (another package of that name shadows the checkout)")
    gnn.QuatToMat = _QuatToMat  # REPLACEMENT: the CUDA-only kernel

    class NormalEstimation(torch.nn.Module):
        """One iteration of the paper's Algorithm 1, as the eval script's module of that name:
        re-weighting by the GNN, then the weighted least-squares plane."""

        def __init__(self):
            super().__init__()
            self.stepWeights = gnn.GNNFixedK()  # the state dict's key

        def forward(self, old_weights, pos, normals, edge_index, dense, stddev):
            weights = self.stepWeights(pos, old_weights, normals, edge_index, dense, stddev)
            cov = covariance.compute_weighted_cov_matrices_dense(pos, weights, dense,
                                                                 edge_index[0])
            return smallest_eigenvector(Sym3Eig, cov), weights

    return types.SimpleNamespace(gnn=gnn, covariance=covariance, radius=radius,
                                 Sym3Eig=Sym3Eig, NormalEstimation=NormalEstimation)


def smallest_eigenvector(solver, cov):
    """(B, 3) the eigenvector of the smallest |eigenvalue| of each (B, 3, 3) `cov`, chosen as
    the eval script chooses it (a sort of |eigenvalues|, the first column)."""
    values, vectors = solver.apply(cov)
    order = values.abs().sort(dim=-1, descending=False)[1]
    return vectors.gather(2, order.view(-1, 1, 3).expand_as(vectors))[:, :, 0]


def load_network(code: types.SimpleNamespace, path: Path):
    """The NormalEstimation module with the weights of `path`, in eval mode, its ReLUs in
    place (inference only)."""
    import torch

    if not path.is_file():
        raise SystemExit(f"error: {path}: no such weights file")
    net = code.NormalEstimation()
    net.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
    for module in net.modules():  # the same values with less memory traffic (no gradients)
        if isinstance(module, torch.nn.ReLU):
            module.inplace = True
    return net.eval()


# ----------------------------------------------------------------------------------------
# One cloud
# ----------------------------------------------------------------------------------------

def estimate_normals(code: types.SimpleNamespace, net, points: np.ndarray, *, k: int,
                     iterations: int, max_edges: int,
                     pidx: np.ndarray | None = None, truth: np.ndarray | None = None,
                     double: bool = False) -> tuple[np.ndarray, list[float]]:
    """The model's normals of one cloud.

    Args:
      code: load_checkout's namespace.
      net: load_network's module.
      points: (N, 3) float coordinates (any units: NormalizeScale is applied).
      k: neighbours per point (the graph has k + 1 entries per point, itself included).
      iterations: re-weighting iterations after the PCA of iteration 0.
      max_edges: the most graph edges in one call of the network (memory); whole cloud when
        N (k + 1) fits.
      pidx, truth: optional (M,) evaluated indices and (N, 3) ground-truth normals, for the
        per-iteration RMSE.
      double: compute in float64 (`net` converted by the caller); float32 as the original.

    Returns:
      ((N, 3) float32 (float64 with `double`) unit normals, unoriented; the angle RMSE in
      degrees at `pidx` after each iteration 0..iterations, or [] without `truth`).
    """
    import torch
    import torch_geometric.transforms as T
    from scipy.spatial import cKDTree
    from torch_geometric.data import Data

    dtype = torch.float64 if double else torch.float32
    pos = T.NormalizeScale()(Data(pos=torch.tensor(points, dtype=dtype))).pos
    n = pos.shape[0]
    batch = torch.zeros(n, dtype=torch.long)
    e16, _ = code.radius.radius_graph(pos, RADIUS, batch=batch,
                                      max_num_neighbors=STDDEV_NEIGHBOURS)
    stddev = torch.sqrt(((pos[e16[1]] - pos[e16[0]]) ** 2).mean()).item()
    _, dense = code.radius.radius_graph(pos, RADIUS, batch=batch, max_num_neighbors=k)
    width = dense.shape[1]  # k + 1
    order = torch.from_numpy(cKDTree(pos.numpy()).indices.astype(np.int64))
    rows = max(1, max_edges // width)
    chunks = [order[i:i + rows] for i in range(0, n, rows)] if n > rows else [torch.arange(n)]
    history: list[float] = []

    def score(normals: torch.Tensor) -> None:
        if truth is not None:
            at = slice(None) if pidx is None else pidx
            cos = np.abs((normals.numpy()[at].astype(np.float64) * truth[at]).sum(1))
            err = np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))
            history.append(float(np.sqrt(np.mean(err * err))))

    def local(chunk: torch.Tensor):
        """The chunk's subgraph: its rows first, then its neighbours with self loops."""
        if chunk.shape[0] == n:
            return chunk, dense, chunk.shape[0]
        nbrs = dense[chunk]
        others = torch.unique(nbrs.reshape(-1))
        inside = torch.zeros(n, dtype=torch.bool)
        inside[chunk] = True
        extra = others[~inside[others]]
        keep = torch.cat([chunk, extra])
        where = torch.full((n,), -1, dtype=torch.long)
        where[keep] = torch.arange(keep.shape[0])
        loops = torch.arange(chunk.shape[0], keep.shape[0]).view(-1, 1).expand(-1, width)
        return keep, torch.cat([where[nbrs], loops]), chunk.shape[0]

    normals = torch.empty(n, 3, dtype=dtype)
    subgraphs = [local(chunk) for chunk in chunks]
    with torch.no_grad():
        for chunk, (keep, sub, m) in zip(chunks, subgraphs, strict=True):  # iteration 0: PCA
            row = torch.arange(keep.shape[0]).repeat_interleave(width)
            cov = code.covariance.compute_cov_matrices_dense(pos[keep], sub, row)
            normals[chunk] = smallest_eigenvector(code.Sym3Eig, cov)[:m]
        score(normals)
        # The eval script's initial weights are 1 / k (not 1 / (k + 1)) on each of the k + 1.
        weights = torch.full((n, width), 1.0 / k, dtype=dtype)
        for _ in range(iterations):
            new_normals, new_weights = torch.empty_like(normals), torch.empty_like(weights)
            for chunk, (keep, sub, m) in zip(chunks, subgraphs, strict=True):
                row = torch.arange(keep.shape[0]).repeat_interleave(width)
                edge = torch.stack([row, sub.reshape(-1)])
                old = torch.cat([weights[chunk],
                                 torch.full((keep.shape[0] - m, width), 1.0 / k, dtype=dtype)])
                nrm, w = net(old.reshape(-1), pos[keep], normals[keep], edge, sub, stddev)
                new_normals[chunk], new_weights[chunk] = nrm[:m], w.view(-1, width)[:m]
            normals, weights = new_normals, new_weights
            score(normals)
    out = normals.numpy().astype(np.float64)
    length = np.linalg.norm(out, axis=1, keepdims=True)
    return (out / np.where(length > 0, length, 1.0)).astype(np.float64 if double else np.float32), \
        history


def check_chunking(code: types.SimpleNamespace, net, *, k: int = 16, seed: int = 0) -> float:
    """Largest angle (degrees) between chunked and whole-cloud normals of a small cloud, both
    in float64 (so that the difference is the chunking's, not float32 rounding)."""
    import copy
    rng = np.random.default_rng(seed)
    sphere = rng.normal(size=(1500, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    plane = np.c_[rng.uniform(-1, 1, (1500, 2)), np.full(1500, -1.2)]
    pts = np.concatenate([sphere, plane]) + rng.normal(scale=0.01, size=(3000, 3))
    net = copy.deepcopy(net).double()
    whole, _ = estimate_normals(code, net, pts, k=k, iterations=2, max_edges=10 ** 9,
                                double=True)
    parts, _ = estimate_normals(code, net, pts, k=k, iterations=2, max_edges=400 * (k + 1),
                                double=True)
    return float(angle_deg(whole, parts).max())


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) unoriented angles in degrees between (N, 3) unit rows, by atan2 (accurate near 0,
    where arccos of a float32 dot product is not)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1),
                                 np.abs((a * b).sum(1))))


# ----------------------------------------------------------------------------------------
# The command
# ----------------------------------------------------------------------------------------

def normals_text(normals: np.ndarray) -> bytes:
    """(N, 3) normals as PCPNet's text rows, "%.6f %.6f %.6f"."""
    rows = np.asarray(normals, dtype=np.float64)
    return (("%.6f %.6f %.6f\n" * rows.shape[0]) % tuple(rows.ravel().tolist())).encode()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dise-dir", type=Path, help=f"a checkout of github.com/{REPO}")
    parser.add_argument("--data", type=Path, help="PCPNet-layout folder")
    parser.add_argument("--testset", default="testset_all.txt", help="list file in --data")
    parser.add_argument("--out", type=Path, help="folder for the <shape>.normals files")
    parser.add_argument("--model", default="network_k64.pt",
                        help="weights file in the checkout's trained_models/")
    parser.add_argument("--k", type=int, default=64, help="neighbours (README: 64)")
    parser.add_argument("--iterations", type=int, default=4, help="iterations (README: 4)")
    parser.add_argument("--max-edges", type=int, default=2_000_000,
                        help="graph edges per network call (memory: about 1 kB each)")
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--recompute", action="store_true", help="redo clouds already written")
    parser.add_argument("--self-check", action="store_true",
                        help="check the replacements (and chunking, with --dise-dir); exit")
    args = parser.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    if args.self_check:
        result = {"replacements_max_deviation": check_replacements()}
        if args.dise_dir is not None:
            code = load_checkout(args.dise_dir)
            net = load_network(code, args.dise_dir / "trained_models" / args.model)
            result["chunked_vs_whole_max_deg"] = check_chunking(code, net)
            assert result["chunked_vs_whole_max_deg"] < 1e-6, result
        print(json.dumps({"self_check": "passed", **result}))
        return 0
    for flag in ("dise_dir", "data", "out"):
        if getattr(args, flag) is None:
            parser.error(f"--{flag.replace('_', '-')} is required")
    if args.k < 3 or args.iterations < 0 or args.max_edges < 1:
        parser.error("--k must be >= 3, --iterations >= 0, --max-edges >= 1")

    from jaxnormals.errors import JaxNormalsError
    from jaxnormals.io import atomic_write, read_pcpnet_cloud, read_shape_list

    code = load_checkout(args.dise_dir)
    net = load_network(code, args.dise_dir / "trained_models" / args.model)
    settings = {"code": REPO, "model": args.model, "k": args.k, "iterations": args.iterations}
    try:
        names = read_shape_list(args.data / args.testset, check_exists=True)
        args.out.mkdir(parents=True, exist_ok=True)
        marker = args.out / "settings.json"
        if marker.is_file() and json.loads(marker.read_text()) != settings \
                and not args.recompute:
            raise SystemExit(f"error: {args.out} holds normals made with "
                             f"{marker.read_text().strip()}; give --recompute or another --out")
        atomic_write(marker, (json.dumps(settings) + "\n").encode())
        info = {"machine": machine(), "torch": torch.__version__,
                "threads": torch.get_num_threads(), **settings}
        for name in names:
            target = args.out / f"{name}.normals"
            if target.is_file() and not args.recompute:
                continue
            cloud = read_pcpnet_cloud(args.data, name)
            start = time.perf_counter()
            normals, history = estimate_normals(
                code, net, cloud.points, k=args.k, iterations=args.iterations,
                max_edges=args.max_edges, pidx=cloud.pidx, truth=cloud.normals)
            seconds = time.perf_counter() - start
            atomic_write(target, normals_text(normals))
            line = {"cloud": name, "points": int(cloud.points.shape[0]),
                    "seconds": round(seconds, 2), **info}
            if history:
                line |= {"rmse_pidx_iteration0": round(history[0], 3),
                         "rmse_pidx_last": round(history[-1], 3)}
            print(json.dumps(line), flush=True)
    except JaxNormalsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
