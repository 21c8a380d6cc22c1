"""Network building blocks shared by tasks: the velocity-net base, embeddings, an MLP, the ADM U-Net, the temporal U-Net."""

from gf.nets.base import VelocityNet
from gf.nets.embeddings import ClassEmbedding, SinusoidalTimeEmbedding, VectorEmbedding
from gf.nets.mlp import MLPVelocityNet
from gf.nets.temporal_unet import TemporalUNet
from gf.nets.unet import ADMUNet
from gf.nets.voicebox import VoiceboxNet

__all__ = ["ADMUNet", "TemporalUNet", "VelocityNet", "ClassEmbedding", "SinusoidalTimeEmbedding", "VectorEmbedding", "MLPVelocityNet", "VoiceboxNet"]
