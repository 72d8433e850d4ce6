"""MA-VLCM losses: value regression, pairwise ranking, the latent (policy-space) contrastive term and
the pinball loss of the interval head. All act on values in the model's normalised units
(``(V - shift) / scale``), so that their weights do not depend on a world's reward scale."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def value_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared error (the paper's ``L_value``)."""
    return F.mse_loss(pred, target)


def ranking_loss(pred: torch.Tensor, target: torch.Tensor, groups: list[str], margin: float = 0.05) -> torch.Tensor:
    """Pairwise logistic ranking: for clips ``i, j`` of the same task with ``target_i > target_j + margin``,
    ``softplus(-(pred_i - pred_j))``; zero when no such pair exists."""
    same = torch.tensor([[a == b for b in groups] for a in groups], device=pred.device)
    better = (target[:, None] - target[None, :] > margin) & same
    if not better.any():
        return pred.sum() * 0.0
    return F.softplus(-(pred[:, None] - pred[None, :]))[better].mean()


def latent_contrastive_loss(embedding: torch.Tensor, positive: torch.Tensor, groups: list[str],
                            margin: float = 0.5) -> torch.Tensor:
    """The policy-space term (paper, eqs. "optimal latent set" and "policy distance"): with the cosine
    distance ``d``, embeddings of clips from the best policy level of their task (``positive``) are pulled
    together, and every sub-optimal clip is pushed to at least ``margin`` from the nearest positive of its
    task: ``mean_pos mean_pos' d(z, z') + mean_neg relu(margin - min_pos d(z_neg, z_pos))``."""
    z = F.normalize(embedding.float(), dim=-1)
    distance = 1.0 - z @ z.T
    same = torch.tensor([[a == b for b in groups] for a in groups], device=z.device)
    pos_pairs = (same & positive[:, None] & positive[None, :]
                 & ~torch.eye(len(groups), dtype=torch.bool, device=z.device))
    neg_to_pos = same & ~positive[:, None] & positive[None, :]
    loss = embedding.sum() * 0.0
    if pos_pairs.any():
        loss = loss + distance[pos_pairs].mean()
    has_pos = neg_to_pos.any(-1)
    if has_pos.any():
        nearest = distance.masked_fill(~neg_to_pos, float("inf")).min(-1).values[has_pos]
        loss = loss + F.relu(margin - nearest).mean()
    return loss


def pinball_loss(quantiles: torch.Tensor, target: torch.Tensor, levels: tuple[float, ...]) -> torch.Tensor:
    """Quantile (pinball) loss of ``quantiles [B, q]`` at ``levels`` against ``target [B]``."""
    tau = torch.tensor(levels, device=quantiles.device, dtype=quantiles.dtype)
    error = target[:, None] - quantiles
    return torch.maximum(tau * error, (tau - 1) * error).mean()


def conformal_margin(lower: torch.Tensor, upper: torch.Tensor, target: torch.Tensor, coverage: float) -> float:
    """Split-conformal (CQR) widening of ``[lower, upper]`` so that it covers ``coverage`` of new data:
    the ``ceil((n + 1) coverage) / n`` quantile of ``max(lower - y, y - upper)`` on a calibration split."""
    scores = torch.maximum(lower - target, target - upper).double()
    n = scores.numel()
    if n == 0:
        raise ValueError("conformal calibration needs at least one calibration clip")
    level = min(1.0, float(torch.ceil(torch.tensor((n + 1) * coverage)) / n))
    return float(torch.quantile(scores, level))
