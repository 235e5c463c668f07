"""Size and cost of the networks: parameter counts and XLA's forward FLOPs per patch.

    netsize.count_params(variables["params"]) == netsize.expected_param_count(config)
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxnormals.config import ModelConfig
from jaxnormals.nets import Variables, apply, init


def count_params(params: Any) -> int:
    """Number of scalars in a parameter pytree."""
    return int(sum(np.prod(np.shape(x)) for x in jax.tree.leaves(params)))


def expected_param_count(config: ModelConfig) -> int:
    """The parameter count derived from the layer widths alone (checks `init`)."""

    def dense(i, o, bias=True):
        return i * o + (o if bias else 0)

    def mlp(i, widths):
        total = 0
        for w in widths:
            total += dense(i, w) + 2 * w  # BatchNorm scale and bias
            i = w
        return total

    def transformer(i, out):
        return (mlp(i, config.stn_point_widths)
                + mlp(config.stn_point_widths[-1], config.stn_fc_widths)
                + dense(config.stn_fc_widths[-1], out))

    c1, c2 = config.point_widths_1[-1], config.point_widths_2[-1]
    per_scale = transformer(3, 4) + mlp(3, config.point_widths_1) + mlp(c1, config.point_widths_2)
    if config.feature_transform:
        per_scale += transformer(c1, c1 * c1)
    if config.plane_classifier:
        w0 = config.classifier_widths[0]
        per_scale += dense(c1, w0) + dense(c2, w0, bias=False) + 2 * w0
        per_scale += mlp(w0, config.classifier_widths[1:]) + dense(config.classifier_widths[-1], 1)
    if config.normal_head == "regress" or config.fit_residual:  # a fit alone has no head
        per_scale += mlp(c2, config.head_widths) + dense(config.head_widths[-1], 3)
    total = config.num_scales * per_scale
    if config.num_scales > 1:
        total += (mlp(config.num_scales * c2, config.gate_widths)
                  + dense(config.gate_widths[-1], config.num_scales))
    return total


def forward_flops_per_patch(config: ModelConfig, *, batch_size: int = 64,
                            variables: Variables | None = None) -> float:
    """Forward FLOPs per patch in inference mode, from XLA's cost analysis of `apply`."""
    if variables is None:
        variables = init(jax.random.key(0), config)
    patches = jnp.zeros((batch_size, config.num_scales, config.num_points, 3), jnp.float32)
    compiled = jax.jit(lambda v, p: apply(v, p, config=config)).lower(variables, patches).compile()
    cost = compiled.cost_analysis()
    if isinstance(cost, list):  # older jax returns one dict per device
        cost = cost[0]
    return float(cost["flops"]) / batch_size
