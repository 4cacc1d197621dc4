"""The descriptor loss and the held-out patch-matching metric used to select checkpoints.

SpinNet-style hardest-in-batch contrastive loss on L2 distances of unit descriptors; validation
reports feature-match recall (FMR), mean inlier ratio (IR) and top-1 patch accuracy.
"""
from __future__ import annotations

import numpy as np

from vrhcf_core.descriptors import DescriptorExtractor

__all__ = ['NEG_MARGIN', 'POS_MARGIN', 'describe_grids', 'distillation_loss',
           'evaluate_patch_matching', 'hardest_contrastive_loss']

POS_MARGIN = 0.1
NEG_MARGIN = 1.4


def hardest_contrastive_loss(anchor, positive, positions=None, *, pos_margin=POS_MARGIN,
                             neg_margin=NEG_MARGIN, exclusion_radius_m: float = 0.1):
    """SpinNet-style hardest-in-batch contrastive loss on (B, D) unit descriptors.

    Negatives closer than `exclusion_radius_m` to the anchor's keypoint (positions (B, 3)) are
    not negatives and are masked out.
    """
    import torch

    distances = torch.cdist(anchor, positive)  # (B, B)
    pos = distances.diagonal()
    mask = torch.eye(len(anchor), dtype=torch.bool, device=anchor.device)
    if positions is not None:
        mask = mask | (torch.cdist(positions, positions) < exclusion_radius_m)
    masked = distances.masked_fill(mask, float('inf'))
    hardest = torch.minimum(masked.min(dim=1).values, masked.min(dim=0).values)
    hardest = torch.where(torch.isfinite(hardest), hardest, torch.full_like(hardest, neg_margin))
    loss = (torch.relu(pos - pos_margin).pow(2).mean()
            + torch.relu(neg_margin - hardest).pow(2).mean())
    return loss, float(pos.detach().mean()), float(hardest.detach().mean())


def distillation_loss(student, teacher):
    """Knowledge distillation on (B, D) unit descriptors: the mean squared L2 distance of the
    student's descriptors to the teacher's (2 - 2 cos), plus the mean squared difference of
    their in-batch similarity matrices (B, B), so the student keeps which patches the teacher
    finds alike, which is what nearest-neighbour matching reads."""
    pointwise = (student - teacher).pow(2).sum(dim=1).mean()
    relational = (student @ student.T - teacher @ teacher.T).pow(2).mean()
    return pointwise + relational


def describe_grids(model, grids: np.ndarray, *, device: str, batch_size: int = 512) -> np.ndarray:
    """Descriptors (N, D) of grids (N, R, Lat, Lon); model None = handcrafted (flattened)."""
    was_training = model.training if model is not None else False
    # float32: validation measures the training network itself, not its bf16 inference twin
    extractor = DescriptorExtractor(model, device=device, batch_size=batch_size,
                                    precision='fp32')
    out = extractor(grids)
    if model is not None and was_training:
        model.train()
    return out


def evaluate_patch_matching(source_desc: np.ndarray, target_desc: np.ndarray,
                            positions: np.ndarray, group: np.ndarray, *,
                            threshold_m: float = 0.1, tau: float = 0.05) -> dict:
    """Per held-out pair: nearest-neighbour matching of its source to its target descriptors.

    IR = share of matches whose target keypoint lies within threshold_m of the true one;
    FMR = share of pairs with IR > tau; top1 = share matched to exactly their own patch.
    """
    ratios, top1 = [], []
    for g in np.unique(group):
        idx = np.flatnonzero(group == g)
        if len(idx) < 2:
            continue
        sim = source_desc[idx] @ target_desc[idx].T  # (n, n)
        nn = sim.argmax(axis=1)
        err = np.linalg.norm(positions[idx][nn] - positions[idx], axis=1)
        ratios.append(float(np.mean(err < threshold_m)))
        top1.append(float(np.mean(nn == np.arange(len(idx)))))
    if not ratios:
        return {'FMR': 0.0, 'IR': 0.0, 'top1': 0.0, 'pairs': 0}
    ratios = np.asarray(ratios)
    return {'FMR': float(np.mean(ratios > tau)), 'IR': float(ratios.mean()),
            'top1': float(np.mean(top1)), 'pairs': len(ratios)}
