"""A small CNN classifier of the real data: the judge of class agreement and the domain-FD feature map."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gf.checkpoint import read_checkpoint


class SmallCNN(nn.Module):
    """conv-conv-pool x2 then a ``feature_dim`` penultimate layer and a linear head."""

    def __init__(self, in_channels: int = 1, image_size: int = 32, num_classes: int = 10, width: int = 32,
                 feature_dim: int = 128) -> None:
        super().__init__()
        self.config = dict(in_channels=in_channels, image_size=image_size, num_classes=num_classes, width=width,
                           feature_dim=feature_dim)
        self.num_classes, self.feature_dim = num_classes, feature_dim
        self.body = nn.Sequential(
            nn.Conv2d(in_channels, width, 3, padding=1), nn.ReLU(), nn.Conv2d(width, width, 3, padding=1), nn.ReLU(),
            nn.MaxPool2d(2),
            nn.Conv2d(width, 2 * width, 3, padding=1), nn.ReLU(), nn.Conv2d(2 * width, 2 * width, 3, padding=1),
            nn.ReLU(), nn.AdaptiveAvgPool2d(4), nn.Flatten(),
        )
        self.fc = nn.Sequential(nn.Dropout(0.25), nn.Linear(2 * width * 16, feature_dim), nn.ReLU())
        self.head = nn.Sequential(nn.Dropout(0.25), nn.Linear(feature_dim, num_classes))

    def features(self, x: Tensor) -> Tensor:
        return self.fc(self.body(x))

    def forward(self, x: Tensor) -> Tensor:
        return self.head(self.features(x))


def save_classifier(model: SmallCNN, path: str | Path, **meta: Any) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"config": model.config, "state_dict": model.state_dict(), "meta": meta}, path)
    return path


def load_classifier(path: str | Path) -> tuple[SmallCNN, dict[str, Any]]:
    """The classifier saved by ``tools/train_classifier.py`` (eval mode) and its metadata."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"classifier checkpoint not found: {path} (train one with tools/train_classifier.py)")
    ckpt = read_checkpoint(path, map_location="cpu", keys=())
    missing = [k for k in ("config", "state_dict") if k not in ckpt]
    if missing:
        raise KeyError(f"{path}: missing key(s) {missing}; not a tools/train_classifier.py checkpoint")
    model = SmallCNN(**ckpt["config"])
    model.load_state_dict(ckpt["state_dict"])
    return model.eval(), dict(ckpt.get("meta", {}))


def train_classifier(train_x: Tensor, train_y: Tensor, val_x: Tensor, val_y: Tensor, num_classes: int,
                     epochs: int = 8, batch_size: int = 128, lr: float = 1e-3, seed: int = 0,
                     log=print) -> tuple[SmallCNN, float]:
    """Train :class:`SmallCNN` with Adam and small random shifts (``size // 16`` pixels); returns it and its validation accuracy."""
    torch.manual_seed(seed)
    model = SmallCNN(in_channels=train_x.shape[1], image_size=train_x.shape[-1], num_classes=num_classes)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    n = train_x.shape[0]
    shift = train_x.shape[-1] // 16  # +-2 pixels at 32x32, none on 8x8 digits
    for epoch in range(epochs):
        model.train()
        perm = torch.randperm(n)
        for i in range(0, n, batch_size):
            idx = perm[i : i + batch_size]
            x = train_x[idx]
            if shift:
                dx, dy = torch.randint(-shift, shift + 1, (2,)).tolist()
                x = torch.roll(x, shifts=(dx, dy), dims=(-2, -1))
            loss = F.cross_entropy(model(x), train_y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
        model.eval()
        with torch.no_grad():
            acc = float((model(val_x).argmax(1) == val_y).float().mean())
        log(f"epoch {epoch + 1}/{epochs}: loss {loss.item():.4f}, val accuracy {acc:.4f}")
    return model.eval(), acc
