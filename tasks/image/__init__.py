"""Class-conditional image generation: FID / domain FD / class agreement sweeps over guidance and NFE."""

from tasks.image.evaluate import ImageTask

__all__ = ["ImageTask"]
