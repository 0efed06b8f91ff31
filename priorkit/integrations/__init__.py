"""Adapters that bring priorkit's priors into training codebases people already run.

- :mod:`priorkit.integrations.mmdet3d`: ``LoadMapPriors``, a pipeline transform for mmdet3d-style
  pipelines (MapTR, MapTRv2, MapQR, VAD) over nuScenes and Argoverse 2 info files.
"""
