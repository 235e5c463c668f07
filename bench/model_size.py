"""Parameter count and forward FLOPs per patch of each preset (XLA cost analysis).

    python bench/model_size.py            # one JSON line per config
"""

import json

import jax

from jaxnormals import nets, netsize
from jaxnormals.config import ModelConfig, load_preset

CONFIGS = {
    "paper-single": ModelConfig(),
    "paper-multi": ModelConfig(scales=(0.01, 0.03, 0.05)),
    "pcpnet-equivalent": ModelConfig(feature_transform=True, plane_classifier=False),
    "cpu": load_preset("configs/cpu.py").model,
}

if __name__ == "__main__":
    for name, config in CONFIGS.items():
        variables = nets.init(jax.random.key(0), config)
        params = netsize.count_params(variables["params"])
        assert params == netsize.expected_param_count(config)
        flops = netsize.forward_flops_per_patch(config, batch_size=16, variables=variables)
        print(json.dumps({"figure": "model_size", "config": name, "params": params,
                          "flops_per_patch": flops,
                          "unit": "FLOP (inference forward, all outputs)"}))
