"""bf16 vs float32 compute of a trained model: validation RMSE and speed, in one run.

    python bench/bf16_accuracy.py RUN [--data DIR] [--points 300]
"""

import argparse
import dataclasses
import json
import time

from jaxnormals.datasets import pcpnet
from jaxnormals.inference import Model, load_model
from jaxnormals.training import resolve_data_dir, validation_rmse


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("run")
    p.add_argument("--data", default=None)
    p.add_argument("--points", type=int, default=300)
    args = p.parse_args()
    model = load_model(args.run)
    config = model.config
    if args.data:
        config = dataclasses.replace(config, data=dataclasses.replace(config.data,
                                                                      data_dir=args.data))
    clouds = pcpnet.load_split(resolve_data_dir(config), config.data.val_list)
    for dtype in ("float32", "bfloat16", "float32", "bfloat16"):
        # both fields: prediction computes in inference.dtype ("model" follows model.dtype)
        cfg = dataclasses.replace(config, model=dataclasses.replace(config.model, dtype=dtype),
                                  inference=dataclasses.replace(config.inference, dtype=dtype))
        m = Model(cfg, model.variables, model.name)
        start = time.perf_counter()
        rmse = validation_rmse(m, clouds, points_per_cloud=args.points)
        print(json.dumps({"figure": "val_rmse_deg", "config": dtype, "value": rmse,
                          "unit": "deg", "seconds": time.perf_counter() - start,
                          "clouds": len(clouds), "points_per_cloud": args.points}))


if __name__ == "__main__":
    main()
