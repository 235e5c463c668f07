"""The CPU preset with the weighted-fit normal head (issue 28): each scale's normal is the
least-squares plane of its patch weighted by the main-plane classifier's probabilities
(`model.normal_head="weighted_fit"`), plus a learned correction from the regression head
that starts at zero (`model.fit_residual`). Everything else is configs/cpu.py.

    python train.py --config configs/fit.py --scales 0.05
"""

import dataclasses

from configs import cpu


def get_config():
    config = cpu.get_config()
    return dataclasses.replace(
        config, name="fit",
        model=dataclasses.replace(config.model, normal_head="weighted_fit", fit_residual=True))
