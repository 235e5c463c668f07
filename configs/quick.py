"""A quick preset: the CPU preset's network trained for a few minutes (a demo, not a model)."""

import dataclasses

from configs import cpu


def get_config():
    config = cpu.get_config()
    return dataclasses.replace(
        config, name="quick",
        data=dataclasses.replace(config.data, patches_per_shape=40, val_points_per_cloud=100),
        train=dataclasses.replace(config.train, epochs=3, log_every_steps=5))
