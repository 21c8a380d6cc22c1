"""Network building blocks shared by tasks: the velocity-net base, embeddings, a small MLP."""

from gf.nets.base import VelocityNet
from gf.nets.embeddings import ClassEmbedding, SinusoidalTimeEmbedding, VectorEmbedding
from gf.nets.mlp import MLPVelocityNet

__all__ = ["VelocityNet", "ClassEmbedding", "SinusoidalTimeEmbedding", "VectorEmbedding", "MLPVelocityNet"]
