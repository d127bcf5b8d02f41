"""2-D embeddings of message vectors (t-SNE) and a number that says how much of the label they
carry (leave-one-out k-nearest-neighbour accuracy), for the messages experiment."""
from __future__ import annotations

import torch


def tsne(points: torch.Tensor, seed: int = 0) -> tuple[torch.Tensor, str]:
    """(K, 2) embedding and the method's name: openTSNE or scikit-learn's t-SNE, else PCA (with
    a name that says so) where neither is installed (`pip install scikit-learn`)."""
    x = points.detach().double().cpu().numpy()
    perplexity = float(max(2.0, min(30.0, (len(x) - 1) / 3.0)))
    try:
        from openTSNE import TSNE as OpenTSNE

        emb = OpenTSNE(perplexity=perplexity, random_state=seed, n_jobs=1).fit(x)
        return torch.as_tensor(emb, dtype=torch.float32), "t-SNE (openTSNE)"
    except ImportError:
        pass
    try:
        from sklearn.manifold import TSNE

        emb = TSNE(n_components=2, perplexity=perplexity, init="pca", random_state=seed).fit_transform(x)
        return torch.as_tensor(emb, dtype=torch.float32), "t-SNE (scikit-learn)"
    except ImportError:
        centred = points.detach().float().cpu() - points.detach().float().cpu().mean(0)
        _, _, v = torch.linalg.svd(centred, full_matrices=False)
        return centred @ v[:2].T, "PCA (install scikit-learn for t-SNE)"


def knn_accuracy(points: torch.Tensor, labels: torch.Tensor, k: int = 5) -> float:
    """Leave-one-out accuracy of a k-NN majority vote in the points' own space."""
    x = points.detach().float().cpu()
    count = len(x)
    if count < 2:
        return float("nan")
    k = min(k, count - 1)
    dist = torch.cdist(x, x)
    dist.fill_diagonal_(float("inf"))
    neighbours = dist.topk(k, largest=False).indices  # (K, k)
    votes = torch.zeros(count, int(labels.max()) + 1).scatter_add_(1, labels.cpu()[neighbours], torch.ones(count, k))
    return (votes.argmax(1) == labels.cpu()).float().mean().item()
