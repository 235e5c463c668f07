"""The paper's preset: widths of ../shared/docs/METHOD.md, SGD lr 1e-4 momentum 0.9, 500 points,
1000 patches per shape per epoch, up to 2000 epochs (a GPU job; see configs/cpu.py)."""

from jaxnormals.config import Config, DataConfig, ModelConfig, TrainConfig


def get_config(scales=(0.05,)) -> Config:
    multi = len(scales) > 1
    return Config(
        name="paper",
        model=ModelConfig(scales=tuple(scales)),
        data=DataConfig(patches_per_shape=1000),
        # Batch 64 for a single scale, 16 for the multi-scale model, as in the paper.
        train=TrainConfig(batch_size=16 if multi else 64, epochs=2000, optimizer="sgd",
                          learning_rate=1e-4, momentum=0.9),
    )

