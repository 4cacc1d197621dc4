"""Correspondences from descriptors: soft correspondence generation (SCG), MNN and NN.

SCG (the paper): cosine similarity ``S`` of L2-normalized descriptors, matching probability
``P = softmax_rows(S / temperature) * softmax_cols(S / temperature)`` and the Top-k entries of
``P`` over the whole matrix, so one keypoint may take part in several correspondences. The paper
does not state a temperature and the authors' released code has no SCG at all (it matches each
source keypoint to its nearest target descriptor, method ``'nn'`` here); the default 0.1 is the
usual dual-softmax temperature (LoFTR) for unit-norm descriptors, whose cosine similarities lie
in [-1, 1] so that a temperature of 1 would make both softmaxes nearly flat.

The (Ks, Kt) matrices are processed in row blocks of at most ``_BLOCK_ELEMENTS`` entries, so
5000 x 5000 needs a few tens of MB instead of several full-size copies.
"""
from __future__ import annotations

import numpy as np
import torch

from vrhcf_core.config import MATCHING_METHODS, MatchingConfig

__all__ = ['MATCHING_METHODS', 'match_descriptors', 'match_from_config']

DEFAULT_TEMPERATURE = 0.1
_BLOCK_ELEMENTS = 1 << 22  # 4 M float32 entries = 16 MB per block
# exp(-2 / T) stays above float32's smallest normal (1.2e-38) for T >= 2 / 87.
_FIXED_SHIFT_MIN_TEMPERATURE = 2.0 / 87.0
_ROW_CANDIDATES = 8  # per row, for the SCG top-k (`_top_entries`)


def _normalized(desc: np.ndarray, name: str, device: torch.device) -> torch.Tensor:
    desc = np.asarray(desc)
    if desc.ndim != 2 or desc.shape[0] == 0 or desc.shape[1] == 0:
        raise ValueError(f'{name} must have shape (K, D) with K, D >= 1, got {desc.shape}')
    if not np.all(np.isfinite(desc)):
        raise ValueError(f'{name} must be finite')
    x = torch.as_tensor(np.ascontiguousarray(desc, dtype=np.float32), device=device)
    return x / x.norm(dim=1, keepdim=True).clamp_min(1e-12)


def _row_blocks(num_rows: int, num_cols: int):
    step = max(1, _BLOCK_ELEMENTS // max(num_cols, 1))
    for start in range(0, num_rows, step):
        yield start, min(num_rows, start + step)


def _empty() -> tuple[np.ndarray, np.ndarray]:
    return np.zeros((0, 2), dtype=np.int64), np.zeros(0, dtype=np.float32)


def _nn(source: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Best target index and cosine similarity per source row."""
    best_idx, best_sim = [], []
    for start, stop in _row_blocks(source.shape[0], target.shape[0]):
        sim, idx = (source[start:stop] @ target.T).max(dim=1)
        best_idx.append(idx)
        best_sim.append(sim)
    return torch.cat(best_idx), torch.cat(best_sim)


def _scg(
    source: torch.Tensor, target: torch.Tensor, top_k: int, temperature: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Top-k of the dual-softmax matrix, in log space: ``log P = 2 S / T - lse_row - lse_col``.

    Unit descriptors bound ``S / T`` by ``1 / T``, so for ``T >= _FIXED_SHIFT_MIN_TEMPERATURE``
    one exponential with the fixed shift ``1 / T`` can neither overflow nor underflow to zero
    and serves both softmaxes; colder temperatures take the log-sum-exp path.
    """
    num_source, num_target = source.shape[0], target.shape[0]
    inv_t = 1.0 / temperature
    lse_row = torch.empty(num_source, device=source.device)
    if temperature >= _FIXED_SHIFT_MIN_TEMPERATURE:
        col_sum = torch.zeros(num_target, device=source.device)
        for start, stop in _row_blocks(num_source, num_target):
            shifted = torch.exp((source[start:stop] @ target.T - 1.0) * inv_t)  # (B, Kt)
            lse_row[start:stop] = shifted.sum(dim=1).log_().add_(inv_t)
            col_sum += shifted.sum(dim=0)
        lse_col = col_sum.log_().add_(inv_t)
    else:
        lse_col = torch.full((num_target,), -float('inf'), device=source.device)
        for start, stop in _row_blocks(num_source, num_target):
            logits = (source[start:stop] @ target.T) * inv_t  # (B, Kt)
            lse_row[start:stop] = torch.logsumexp(logits, dim=1)
            lse_col = torch.logaddexp(lse_col, torch.logsumexp(logits, dim=0))
    flat, val = _top_entries(
        lambda start, stop: _log_p(source[start:stop], target, inv_t, lse_row[start:stop],
                                   lse_col),
        num_source, num_target, top_k)
    return flat // num_target, flat % num_target, val.exp()


def _log_p(source_rows: torch.Tensor, target: torch.Tensor, inv_t: float,
           lse_rows: torch.Tensor, lse_col: torch.Tensor) -> torch.Tensor:
    """Rows (B, Kt) of the dual-softmax log-probability ``2 S / T - lse_row - lse_col``."""
    log_p = (source_rows @ target.T).mul_(2.0 * inv_t)
    log_p -= lse_rows[:, None]
    log_p -= lse_col[None, :]
    return log_p


def _top_entries(rows_of, num_rows: int, num_cols: int,
                 top_k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``top_k`` largest entries of a (num_rows, num_cols) matrix given by row blocks
    (``rows_of(start, stop)`` -> (stop - start, num_cols), the same values for the same block):
    flat indices and values, by value descending and, among equal values, by flat index.

    One `topk` over the flattened matrix with k ~ num_rows took 30 ms at 1769 x 1546 on this
    project's CPU. Instead each row gives its ``_ROW_CANDIDATES`` best (`topk` along rows, 3 ms
    there); the k-th best of those, tau, is at most the k-th best overall, so every entry of
    the answer is >= tau. A row whose last candidate is below tau holds all its entries >= tau
    among its candidates; the few others ("full" rows) give every entry >= tau, from their
    block (kept when there is one block, computed again otherwise). The answer is the top
    ``top_k`` of that candidate set: exact.
    """
    m = min(_ROW_CANDIDATES, num_cols)
    blocks = list(_row_blocks(num_rows, num_cols))
    values, flats, bounds = [], [], []
    block = None
    for start, stop in blocks:
        block = rows_of(start, stop)  # (B, num_cols)
        val, col = block.topk(m, dim=1)  # (B, m), each row descending
        rows = torch.arange(start, stop, device=block.device)
        values.append(val)
        flats.append(col + rows[:, None] * num_cols)
        bounds.append(val[:, -1])
    values, flats, bounds = torch.cat(values), torch.cat(flats), torch.cat(bounds)  # (R, m)
    k = min(top_k, num_rows * num_cols)
    if m < num_cols:
        tau = (values.reshape(-1).topk(k).values[-1] if k <= values.numel()
               else torch.tensor(-float('inf'), device=values.device))
        full = bounds >= tau  # rows that may hold more entries >= tau than their candidates
        keep = ~full
        values, flats = [values[keep].reshape(-1)], [flats[keep].reshape(-1)]
        for start, stop in blocks:
            rows = torch.nonzero(full[start:stop])[:, 0]  # within the block
            if rows.numel() == 0:
                continue
            part = (block if len(blocks) == 1 else rows_of(start, stop))[rows]
            row, col = torch.nonzero(part >= tau, as_tuple=True)
            values.append(part[row, col])
            flats.append(col + (rows[row] + start) * num_cols)
        values, flats = torch.cat(values), torch.cat(flats)
        above = values >= tau  # the other candidates of the rows cannot be in the answer
        values, flats = values[above], flats[above]
    values, flats = values.reshape(-1), flats.reshape(-1)
    order = torch.argsort(flats)  # ties by flat index: independent of blocks and candidates
    values, flats = values[order], flats[order]
    order = torch.argsort(values, descending=True, stable=True)[:k]
    return flats[order], values[order]


def match_descriptors(
    source_desc: np.ndarray,
    target_desc: np.ndarray,
    *,
    method: str = 'scg',
    top_k: int | None = None,
    temperature: float = DEFAULT_TEMPERATURE,
    device: str | torch.device = 'cpu',
) -> tuple[np.ndarray, np.ndarray]:
    """Match descriptors ``source_desc`` (Ks, D) to ``target_desc`` (Kt, D).

    Descriptors are L2-normalized here (any scale is accepted).

    - ``'scg'``: the ``top_k`` largest entries of ``P = softmax_rows(S/T) * softmax_cols(S/T)``
      over the whole (Ks, Kt) matrix (``top_k`` None: Ks), sorted by P descending; scores = P.
    - ``'mnn'``: mutual nearest neighbours by cosine similarity, sorted by source index;
      scores = cosine similarity.
    - ``'nn'``: the nearest target for every source keypoint (the authors' released matcher),
      sorted by source index; scores = cosine similarity.

    ``top_k`` also caps ``'mnn'`` and ``'nn'`` (keeping the highest similarities) when given.
    Returns ``pairs`` (C, 2) int64 ``[source_idx, target_idx]`` and ``scores`` (C,) float32.
    """
    if method not in MATCHING_METHODS:
        raise ValueError(f'method must be one of {MATCHING_METHODS}, got {method!r}')
    if top_k is not None and int(top_k) < 0:
        raise ValueError(f'top_k must be >= 0 or None, got {top_k}')
    if not (np.isfinite(temperature) and temperature > 0.0):
        raise ValueError(f'temperature must be finite and > 0, got {temperature}')
    device = torch.device(device)
    with torch.inference_mode():
        source = _normalized(source_desc, 'source_desc', device)  # (Ks, D)
        target = _normalized(target_desc, 'target_desc', device)  # (Kt, D)
        if source.shape[1] != target.shape[1]:
            raise ValueError(
                f'source_desc and target_desc must have the same dimension D, got '
                f'{source.shape[1]} and {target.shape[1]}')
        if top_k is not None and int(top_k) == 0:
            return _empty()
        if method == 'scg':
            k = source.shape[0] if top_k is None else int(top_k)
            source_idx, target_idx, scores = _scg(source, target, k, float(temperature))
        else:
            target_idx, scores = _nn(source, target)  # (Ks,)
            source_idx = torch.arange(source.shape[0], device=device)
            if method == 'mnn':
                back_idx, _ = _nn(target, source)  # (Kt,)
                mutual = back_idx[target_idx] == source_idx
                source_idx, target_idx, scores = (
                    source_idx[mutual], target_idx[mutual], scores[mutual])
            if top_k is not None and int(top_k) < source_idx.numel():
                keep = torch.sort(scores.topk(int(top_k)).indices).values
                source_idx, target_idx, scores = source_idx[keep], target_idx[keep], scores[keep]
        pairs = torch.stack([source_idx, target_idx], dim=1).to(torch.int64)
        return pairs.cpu().numpy(), scores.to(torch.float32).cpu().numpy()


def match_from_config(
    source_desc: np.ndarray,
    target_desc: np.ndarray,
    matching: MatchingConfig,
    *,
    device: str | torch.device = 'cpu',
) -> tuple[np.ndarray, np.ndarray]:
    """`match_descriptors` with the options of `matching` (its `top_k` 0: as many as Ks)."""
    return match_descriptors(source_desc, target_desc, method=matching.method,
                             top_k=matching.top_k or None, temperature=matching.temperature,
                             device=device)
