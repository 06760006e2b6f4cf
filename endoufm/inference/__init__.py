"""Inference on one's own data (``scripts/predict.py``; docs/evaluation.md).

- ``predict``: depth (and the reflectance / shading decomposition) of an image, a folder or a video from a
  trained checkpoint, and the command's loop (its options: ``endoufm.options.commands``);
- ``point_cloud``: intrinsics, back-projection of depth to coloured points, PLY writing and reading.
"""
