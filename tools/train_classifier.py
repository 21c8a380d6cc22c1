"""Train the real-data classifier used for class agreement and the domain FD of the image task.

    python tools/train_classifier.py --data mnist --out results/classifiers/mnist5k_cnn.pt

It trains on the DataModule's training split and reports accuracy on its held-out split (the same
split the generative models use), so the judge never saw the validation digits.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from datamodules.images import DigitsDataModule, MNISTDataModule  # noqa: E402
from tasks.image.classifier import save_classifier, train_classifier  # noqa: E402

DATA = {"mnist": MNISTDataModule, "digits": DigitsDataModule}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", choices=sorted(DATA), default="mnist")
    p.add_argument("--epochs", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    dm = DATA[a.data]()
    dm.setup()
    model, acc = train_classifier(dm.train_x, dm.train_y, dm.val_x, dm.val_y, dm.num_classes, epochs=a.epochs,
                                  seed=a.seed)
    path = save_classifier(model, a.out, dataset=dm.dataset_name, val_accuracy=acc, epochs=a.epochs, seed=a.seed,
                           num_train=int(dm.train_x.shape[0]), num_val=int(dm.val_x.shape[0]))
    print(f"saved {path} (val accuracy {acc:.4f} on {dm.val_x.shape[0]} held-out images)")


if __name__ == "__main__":
    main()
