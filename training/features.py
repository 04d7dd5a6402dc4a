"""What training and export share: backbone features of image files, the k-means initialisation of the
NetVLAD layer, and the PCA-whitening folded into the model."""

from __future__ import annotations

import numpy as np
import torch
from tqdm import tqdm

from vpr.vlad import PCAWhitening
from vpr.vocab import kmeans

from .data import load_inputs
from .model import NetVLADModel


@torch.no_grad()
def backbone_features(
    model: NetVLADModel, paths, size, batch: int = 16, stop: int | None = None
) -> torch.Tensor:
    """[N, C, h, w] frozen backbone features (blocks before stop; all by default), with a progress bar."""
    out = []
    model.eval()
    for i in tqdm(range(0, len(paths), batch), desc="backbone", unit="batch"):
        out.append(model.backbone(torch.from_numpy(load_inputs(paths[i : i + batch], size)), stop=stop))
    return torch.cat(out)


def init_netvlad(model: NetVLADModel, feats: torch.Tensor, seed: int) -> None:
    """Centroids and assignment from k-means on L2-normalised local features of the database."""
    local = (
        torch.nn.functional.normalize(feats, dim=1).permute(0, 2, 3, 1).reshape(-1, feats.shape[1]).numpy()
    )
    rng = np.random.default_rng(seed)
    sample = local[rng.choice(len(local), min(len(local), 50_000), replace=False)]
    centroids = kmeans(sample, model.pool.centroids.shape[0], 20, seed)
    model.pool.init_from_kmeans(centroids, sample)


def fit_whitening(model: NetVLADModel, db_desc: np.ndarray, dim: int) -> None:
    """PCA-whitening of the trained descriptors, folded into the model as a linear layer."""
    pca = PCAWhitening.fit(db_desc, dim)
    model.set_whitening(pca.mean, pca.proj)
