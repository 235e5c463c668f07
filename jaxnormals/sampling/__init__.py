"""Patch sampling: cKDTree balls, PCPNet's patch rules, LPFC labels, the training order.

The host side of the input pipeline (NumPy/SciPy only, no JAX):

- :class:`PatchSampler` builds one :class:`scipy.spatial.cKDTree` per cloud and cuts
  multi-scale patches around given centre points: all points within r of the centre
  (the centre included), K of them drawn uniformly without replacement when the ball
  holds at least K, resampled uniformly with replacement when it holds fewer (never
  zero padding), translated to the centre and divided by r so they lie in the unit
  ball. Radii are fractions of the cloud's bounding-box diagonal (the paper's rule,
  ``neighbourhood="bbox"``), or absolute (``radii=``); with ``neighbourhood="knn"`` a
  patch is the K_s nearest neighbours of its centre, divided by the distance to the
  K_s-th, so it follows the local density and no global quantity enters
  (docs/NEIGHBOURHOODS.md).
- :func:`plane_labels` computes the Local Plane Features Constraint (LPFC) labels.
- :class:`TrainBatches` yields the batches of one training epoch, reproducible from
  ``(seed, epoch)`` alone, with cheap resumption through ``start_batch``.
- :func:`prefetch` runs any batch iterator in a background thread.

Everything is vectorised over the balls of a batch: one ``query_ball_point`` call
for all centres and all scales, the returned lists flattened once, and the random
selection done with segmented NumPy operations.

The modules, by job:

    patches      PatchBatch, PatchSampler (the three neighbourhood rules), point_keys,
                 leaf_rank, tree_order
    grid         CellGrid: rejection sampling of dense balls
    labels       plane_labels
    order        epoch_center_indices, TrainBatches
    prefetching  Prefetcher, prefetch
"""

from jaxnormals.config import NEIGHBOURHOODS
from jaxnormals.sampling.labels import plane_labels
from jaxnormals.sampling.order import TrainBatches, epoch_center_indices
from jaxnormals.sampling.patches import PatchBatch, PatchSampler, leaf_rank, point_keys, tree_order
from jaxnormals.sampling.prefetching import Prefetcher, prefetch

__all__ = [
    "NEIGHBOURHOODS",
    "PatchBatch",
    "PatchSampler",
    "Prefetcher",
    "TrainBatches",
    "epoch_center_indices",
    "leaf_rank",
    "plane_labels",
    "point_keys",
    "prefetch",
    "tree_order",
]
