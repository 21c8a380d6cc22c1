"""The 2-D Gaussian-mixture task: evaluation against the known mixture."""

from tasks.toy2d.evaluate import Toy2DTask

__all__ = ["Toy2DTask"]
