"""The 8-mode ring toy (paper Fig. 1): :mod:`torchrl_flowvla.experiments.toy_ring` (usage there)."""

from torchrl_flowvla.experiments.toy_ring import main

if __name__ == "__main__":
    main()
