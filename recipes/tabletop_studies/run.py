"""The remaining VLA studies (paper Section 5 and appendix), study=...: :mod:`torchrl_flowvla.experiments.tabletop.studies.main` (usage there)."""

from torchrl_flowvla.experiments.tabletop.studies.main import main

if __name__ == "__main__":
    main()
