"""Network building blocks shared by tasks: the velocity-net base, embeddings, an MLP, the ADM U-Net."""

from gf.nets.base import VelocityNet
from gf.nets.embeddings import ClassEmbedding, SinusoidalTimeEmbedding, VectorEmbedding
from gf.nets.mlp import MLPVelocityNet
from gf.nets.unet import ADMUNet

__all__ = ["ADMUNet", "VelocityNet", "ClassEmbedding", "SinusoidalTimeEmbedding", "VectorEmbedding", "MLPVelocityNet"]
