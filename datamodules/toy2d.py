"""The paper's illustrative example (``fig:guidance_weight_2d``): a 2-D mixture of Gaussians.

``y`` is the index of the mixture component and ``q(x1 | y) = N(mu_y, std^2 I)`` is a single
component; the means sit evenly on a circle of the given radius. Batches are ``(x, y)`` with
``x`` float ``(B, 2)`` and ``y`` long ``(B,)``.
"""

from __future__ import annotations

import math

import torch
from lightning.pytorch import LightningDataModule
from torch import Tensor
from torch.utils.data import DataLoader, TensorDataset

from datamodules.loaders import train_loader


class GaussianMixture2D:
    """``q(x, y) = pi_y N(x | mu_y, std^2 I)`` with equal weights and means on a circle."""

    def __init__(self, num_components: int = 3, radius: float = 1.0, std: float = 0.35) -> None:
        if num_components < 1:
            raise ValueError(f"num_components must be >= 1, got {num_components}")
        if std <= 0:
            raise ValueError(f"std must be > 0, got {std}")
        self.num_components, self.radius, self.std = num_components, float(radius), float(std)
        angles = math.pi / 2 + 2 * math.pi * torch.arange(num_components, dtype=torch.float64) / num_components
        self.means = radius * torch.stack([torch.cos(angles), torch.sin(angles)], dim=1)

    def sample(self, n: int, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        y = torch.randint(0, self.num_components, (n,), generator=generator)
        x = self.means[y] + self.std * torch.randn(n, 2, generator=generator, dtype=torch.float64)
        return x.float(), y

    def component_log_prob(self, x: Tensor) -> Tensor:
        """``log N(x | mu_k, std^2 I)`` for every component ``k``: shape ``(N, K)``."""
        d2 = ((x.double()[:, None, :] - self.means[None]) ** 2).sum(-1)
        return -0.5 * d2 / self.std**2 - math.log(2 * math.pi * self.std**2)

    def posterior(self, x: Tensor) -> Tensor:
        """``q(y | x)`` for every component: shape ``(N, K)``."""
        return torch.softmax(self.component_log_prob(x), dim=1)


class Toy2DMixtureDataModule(LightningDataModule):
    """Train/val/test samples of :class:`GaussianMixture2D`, drawn once from a fixed seed."""

    dim = 2

    def __init__(
        self,
        num_components: int = 3,
        radius: float = 1.0,
        std: float = 0.35,
        num_train: int = 20000,
        num_val: int = 2000,
        batch_size: int = 256,
        seed: int = 0,
    ) -> None:
        super().__init__()
        self.save_hyperparameters()
        self.mixture = GaussianMixture2D(num_components, radius, std)
        self.num_components = num_components
        self.batch_size, self.num_train, self.num_val, self.seed = batch_size, num_train, num_val, seed

    def setup(self, stage: str | None = None) -> None:
        g = torch.Generator().manual_seed(self.seed)
        self.train_set = TensorDataset(*self.mixture.sample(self.num_train, g))
        self.val_set = TensorDataset(*self.mixture.sample(self.num_val, g))
        self.test_set = TensorDataset(*self.mixture.sample(self.num_val, g))

    def train_dataloader(self) -> DataLoader:
        """Shuffled by ``seed`` and resumable mid-epoch (:func:`datamodules.loaders.train_loader`)."""
        return train_loader(self.train_set, batch_size=self.batch_size, seed=self.seed)

    def val_dataloader(self) -> DataLoader:
        return DataLoader(self.val_set, batch_size=self.batch_size)

    def test_dataloader(self) -> DataLoader:
        return DataLoader(self.test_set, batch_size=self.batch_size)

    def predict_dataloader(self) -> DataLoader:
        return DataLoader(self.test_set, batch_size=self.batch_size)
