"""Datasets: one reader per dataset layout (StereoKP, MicroCT, Hamlyn, DaVinci, SCARED, the
synthetic benchmark) yielding the Sample contract (:mod:`~cmde.data.sample`), their transforms,
sampling and Lightning DataModules."""
