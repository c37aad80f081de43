"""Class-to-image (paper Section 4): the sparse-condition contrast, a U-shaped v-MSE profile.

The experiment is :mod:`torchrl_flowvla.experiments.class_to_image` (its config and presets:
``torchrl_flowvla/experiments/conf/class_to_image/``); this script is its Hydra main.

    python recipes/class_to_image/train.py preset=ci|cpu|paper ...
    python -m torchrl_flowvla.experiments.class_to_image preset=ci|cpu|paper ...   # the same
"""

from __future__ import annotations

from torchrl_flowvla.experiments.class_to_image import main

if __name__ == "__main__":
    main()
