"""The H10 time-schedule table (paper Section 5): :mod:`torchrl_flowvla.experiments.tabletop.schedules` (usage there)."""

from torchrl_flowvla.experiments.tabletop.schedules import main

if __name__ == "__main__":
    main()
