"""Image-to-text MNIST (paper Section 4, Figs. 4-6): which time schedules decode in one step.

The experiment is :mod:`torchrl_flowvla.experiments.mnist_image_to_text` (its config and presets:
``torchrl_flowvla/experiments/conf/mnist_image_to_text/``); this script is its Hydra main.

    python recipes/mnist_image_to_text/train.py preset=ci|cpu|paper ...
    python -m torchrl_flowvla.experiments.mnist_image_to_text preset=ci|cpu|paper ...   # the same
"""

from __future__ import annotations

from torchrl_flowvla.experiments.mnist_image_to_text import main

if __name__ == "__main__":
    main()
