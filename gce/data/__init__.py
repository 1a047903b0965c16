"""Datasets: readers of the real layouts, SynthCat, sample building, DataModules, augmentation.

- :mod:`gce.data.housecat6d`, :mod:`gce.data.nocs`: readers of HouseCat6D and NOCS
  (CAMERA25 / REAL275, DPDN/SPD-preprocessed) exactly as published (docs/datasets.md);
- :mod:`gce.data.synthcat`: the procedural dataset written in the HouseCat6D layout;
- :mod:`gce.data.sample`: the AG-Pose sample builder and the batch format;
- :mod:`gce.data.augment`: batched on-device augmentation;
- :mod:`gce.data.datamodules`: the LightningDataModules registered in ``gce.datasets``;
- :mod:`gce.commands.data`: ``gce data check | show | stats``.
"""
