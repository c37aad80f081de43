"""Image-to-text MNIST (paper Section 4, Figs. 4-6): :mod:`torchrl_flowvla.experiments.mnist_image_to_text` (usage there)."""

from torchrl_flowvla.experiments.mnist_image_to_text import main

if __name__ == "__main__":
    main()
