"""The H10 time-schedule table (paper Section 5): :mod:`torchrl_flowvla.experiments.tabletop_schedules` (usage there)."""

from torchrl_flowvla.experiments.tabletop_schedules import main

if __name__ == "__main__":
    main()
