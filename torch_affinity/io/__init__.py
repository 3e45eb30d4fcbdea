"""Reading and writing user files, each kind in its own module.

- :mod:`torch_affinity.io.atomic`: the one atomic-write helper (temporary file beside the target,
  fsync, ``os.replace``) that every writer of the package uses.
- :mod:`torch_affinity.io.exr`: OpenEXR images (environment maps, rendered images with their records).
- :mod:`torch_affinity.io.png`: 8-bit sRGB PNG previews.

The submodules are not imported here, so ``import torch_affinity.io`` loads nothing heavy.
"""
