"""Class-to-image, the sparse-condition contrast (paper Section 4): :mod:`torchrl_flowvla.experiments.class_to_image` (usage there)."""

from torchrl_flowvla.experiments.class_to_image import main

if __name__ == "__main__":
    main()
