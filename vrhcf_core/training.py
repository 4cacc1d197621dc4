"""Training the 3DCCN descriptor (`vrhcf train`).

Data: patch pairs mined from simulated cross-source pairs with ground-truth correspondences
(or 3DMatch fragments), with the paper's density-inconsistency augmentation: source and target
are each voxel-downsampled with an independent random voxel size ~ U(0, 0.1) m, and each patch is
randomly rotated before its local reference frame is computed. Mined grids are cached on disk so
epochs do not re-simulate.

Loss and schedule as SpinNet / the paper: hardest-in-batch contrastive loss on L2 distances of
unit descriptors, batch 64, Adam lr 1e-3 halved every 5 epochs. Validation on held-out scenes
reports feature-match recall (FMR: share of held-out pairs whose descriptor nearest-neighbour
matches have inlier ratio > 0.05), the mean inlier ratio (IR) and top-1 patch accuracy. The best
checkpoint by validation IR is kept; training resumes from a weights file and its metadata.
"""
from __future__ import annotations

import csv
from dataclasses import dataclass
import json
import logging
import math
from pathlib import Path
import sys
import time
from typing import Optional, Sequence

import numpy as np
from scipy.spatial import cKDTree

from vrhcf_core.config import RegistrationConfig
from vrhcf_core.descriptors import describe_keypoints, resolve_device
from vrhcf_core.keypoints import sample_keypoints
from vrhcf_core.preprocess import preprocess_cloud
from vrhcf_core.transforms import apply_transform, random_rotation

__all__ = ['MinedPatches', 'TrainOptions', 'evaluate_patch_matching', 'hardest_contrastive_loss',
           'mine_pair', 'mine_patches', 'mine_simulated', 'train']

LOGGER = logging.getLogger(__name__)
POSITIVE_RADIUS_M = 0.05  # a source keypoint with a target point this close has a match
POS_MARGIN = 0.1
NEG_MARGIN = 1.4


@dataclass
class MinedPatches:
    source: np.ndarray  # (N, R, Lat, Lon) float32 normalized grids around source keypoints
    target: np.ndarray  # (N, R, Lat, Lon) grids around the corresponding target points
    positions: np.ndarray  # (N, 3) keypoint positions in the target frame (for negatives)
    group: np.ndarray  # (N,) int pair index (held-out evaluation is per pair)

    def __len__(self) -> int:
        return len(self.source)

    def save(self, path: Path) -> None:
        np.savez(path, source=self.source, target=self.target, positions=self.positions,
                 group=self.group)

    @staticmethod
    def load(path: Path) -> 'MinedPatches':
        with np.load(path, allow_pickle=False) as data:
            return MinedPatches(data['source'], data['target'], data['positions'],
                                data['group'])

    @staticmethod
    def concatenate(parts: Sequence['MinedPatches']) -> 'MinedPatches':
        return MinedPatches(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                              ('source', 'target', 'positions', 'group')))


def mine_pair(source: np.ndarray, target: np.ndarray, T_target_source: np.ndarray,
              config: RegistrationConfig, *, num_keypoints: int, rng: np.random.Generator,
              augment: bool = True, group: int = 0) -> Optional[MinedPatches]:
    """Grids of corresponding patches of one cross-source pair (None when no overlap)."""
    vg, pc = config.voxel_grid, config.patches
    base_voxel = config.source_preprocess.voxel_size_m
    if augment:  # density inconsistency: independent voxel sizes ~ U(0, 0.1) m
        voxels = rng.uniform(0.0, 0.1, size=2)
        voxels = np.maximum(voxels, 0.5 * base_voxel)
    else:
        voxels = (base_voxel, config.target_preprocess.voxel_size_m)
    source = preprocess_cloud(source, voxel_size_m=float(voxels[0]), max_points=120_000, rng=rng)
    target = preprocess_cloud(target, voxel_size_m=float(voxels[1]), max_points=120_000, rng=rng)
    if len(source) < 50 or len(target) < 50:
        return None
    source_in_target = apply_transform(source, T_target_source)
    tree = cKDTree(target)
    distances, nearest = tree.query(source_in_target, distance_upper_bound=POSITIVE_RADIUS_M)
    has_match = np.flatnonzero(np.isfinite(distances))
    if len(has_match) < 16:
        return None
    chosen = has_match[sample_keypoints(source[has_match], num_keypoints, method='fps', rng=rng)]
    source_centers = source[chosen]
    target_centers = target[nearest[chosen]]
    grids = []
    for cloud, centers in ((source, source_centers), (target, target_centers)):
        if augment:  # rotate the whole cloud: the LRF must absorb it
            R = random_rotation(rng)
            cloud, centers = cloud @ R.T, centers @ R.T
        grids.append(describe_keypoints(
            cloud, centers, radius_m=pc.radius_m, num_points=pc.num_points,
            num_radial=vg.num_radial, num_latitude=vg.num_latitude,
            num_longitude=vg.num_longitude, soft=vg.soft, normalization=vg.normalization,
            rng=rng).grids)
    return MinedPatches(grids[0], grids[1], source_in_target[chosen].astype(np.float32),
                        np.full(len(chosen), group, dtype=np.int64))


def simulated_pairs(seeds: Sequence[int], *, scenarios: Sequence[str]):
    """(source, target, T_target_source) from the simulator, cycling through the scenarios."""
    from vrhcf_core.sim import make_pair

    for i, seed in enumerate(seeds):
        scenario, difficulty = _scenario_of(i, scenarios)
        try:
            pair = make_pair(int(seed), scenario=scenario, difficulty=difficulty)
        except RuntimeError as exc:  # a room with no usable view: skip it, keep the rest
            LOGGER.warning('skipping training scene %d: %s', seed, exc)
            continue
        yield pair.source, pair.target, pair.T_target_source


def _scenario_of(index: int, scenarios: Sequence[str]) -> tuple[str, str]:
    """The i-th training pair cycles through the scenarios, then alternates easy / hard."""
    return scenarios[index % len(scenarios)], 'hard' if (index // len(scenarios)) % 2 else 'easy'


def _mine_simulated_one(job) -> Optional[MinedPatches]:
    """Worker: simulate pair `index` (room `pair_seed`) and mine it with its own rng."""
    index, pair_seed, scenarios, config, num_keypoints, seed, augment = job
    from vrhcf_core.sim import make_pair

    scenario, difficulty = _scenario_of(index, scenarios)
    try:
        pair = make_pair(int(pair_seed), scenario=scenario, difficulty=difficulty)
    except RuntimeError as exc:  # a room with no usable view: skip it, keep the rest
        LOGGER.warning('skipping training scene %d: %s', pair_seed, exc)
        return None
    rng = np.random.default_rng((int(seed), int(pair_seed)))
    return mine_pair(pair.source, pair.target, pair.T_target_source, config,
                     num_keypoints=num_keypoints, rng=rng, augment=augment, group=index)


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)


def mine_simulated(seeds: Sequence[int], config: RegistrationConfig, *, scenarios: Sequence[str],
                   num_keypoints: int, seed: int, augment: bool, cache: Optional[Path] = None,
                   workers: int = 1, progress: bool = True) -> MinedPatches:
    """Simulate and mine one pair per room seed, in `workers` processes (cached when given).

    Each pair draws from its own generator seeded by (seed, room seed), so the mined data does
    not depend on the number of workers; `group` is the pair's index in `seeds`.
    """
    from concurrent.futures import ProcessPoolExecutor
    import multiprocessing

    from tqdm import tqdm

    if cache is not None and Path(cache).is_file():
        LOGGER.info('using cached patches %s', cache)
        return MinedPatches.load(Path(cache))
    jobs = [(i, s, tuple(scenarios), config, num_keypoints, seed, augment)
            for i, s in enumerate(seeds)]
    bar = dict(total=len(jobs), desc='mining patches', disable=not progress, file=sys.stderr)
    if workers <= 1:
        parts = [_mine_simulated_one(job) for job in tqdm(jobs, **bar)]
    else:
        context = multiprocessing.get_context('spawn')  # no forked torch / OpenMP state
        with ProcessPoolExecutor(workers, mp_context=context, initializer=_init_worker) as pool:
            parts = list(tqdm(pool.map(_mine_simulated_one, jobs, chunksize=4), **bar))
    return _collect(parts, cache)


def mine_patches(pairs, config: RegistrationConfig, *, num_keypoints: int, seed: int,
                 augment: bool, cache: Optional[Path] = None,
                 progress: bool = True) -> MinedPatches:
    """Mine every pair (cached to `cache` .npz when given)."""
    from tqdm import tqdm

    if cache is not None and Path(cache).is_file():
        LOGGER.info('using cached patches %s', cache)
        return MinedPatches.load(Path(cache))
    rng = np.random.default_rng(seed)
    parts = []
    for group, (source, target, T) in enumerate(tqdm(pairs, desc='mining patches',
                                                     disable=not progress, file=sys.stderr)):
        mined = mine_pair(source, target, T, config, num_keypoints=num_keypoints, rng=rng,
                          augment=augment, group=group)
        parts.append(mined)
    return _collect(parts, cache)


def _collect(parts: Sequence[Optional[MinedPatches]], cache: Optional[Path]) -> MinedPatches:
    """One MinedPatches from the pairs that had overlap (None: skipped), cached when asked."""
    parts = [p for p in parts if p is not None]
    if not parts:
        raise ValueError('training data: no pair had overlapping patches to mine')
    patches = MinedPatches.concatenate(parts)
    if cache is not None:
        Path(cache).parent.mkdir(parents=True, exist_ok=True)
        patches.save(Path(cache))
    return patches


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


def describe_grids(model, grids: np.ndarray, *, device: str, batch_size: int = 512) -> np.ndarray:
    """Descriptors (N, D) of grids (N, R, Lat, Lon); model None = handcrafted (flattened)."""
    from vrhcf_core.descriptors import DescriptorExtractor

    was_training = model.training if model is not None else False
    extractor = DescriptorExtractor(model, device=device, batch_size=batch_size)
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


@dataclass
class TrainOptions:
    preset: str = 'fast'
    epochs: int = 20
    batch_size: int = 64
    lr: float = 1e-3
    lr_halve_every: int = 5
    train_pairs: int = 120
    val_pairs: int = 24
    keypoints_per_pair: int = 256
    seed: int = 0
    device: str = 'auto'
    output: Path = Path('weights.safetensors')
    data_dir: Optional[Path] = None  # cache folder for mined patches
    resume: Optional[Path] = None
    scenarios: tuple[str, ...] = ('kinect-lidar', 'kinect-sfm')
    max_steps_per_epoch: int = 0  # 0 = whole epoch (smoke tests cap it)
    progress: bool = True
    input_transform: Optional[str] = None  # override the preset's network.input_transform
    workers: int = 1  # processes that simulate and mine the training pairs
    normalization: Optional[str] = None  # override voxel_grid.normalization ('msn' | 'sphere')
    pooling: Optional[str] = None  # override network.pooling ('lat_lon' | 'longitude')


def _simulated_datasets(opts: TrainOptions, config: RegistrationConfig):
    # Training and validation scenes come from disjoint seed ranges (held-out scenes).
    train_seeds = range(1000 + opts.seed * 100_000, 1000 + opts.seed * 100_000 + opts.train_pairs)
    val_seeds = range(900_000 + opts.seed * 1000, 900_000 + opts.seed * 1000 + opts.val_pairs)
    cache = Path(opts.data_dir) if opts.data_dir else None
    vg = config.voxel_grid
    norm = '' if vg.normalization == 'msn' else f'_{vg.normalization}'
    tag = (f'{config.name}_{vg.num_radial}x{vg.num_latitude}x{vg.num_longitude}{norm}'
           f'_k{opts.keypoints_per_pair}_s{opts.seed}_v2')
    common = dict(scenarios=opts.scenarios, num_keypoints=opts.keypoints_per_pair,
                  workers=opts.workers, progress=opts.progress)
    train = mine_simulated(train_seeds, config, seed=opts.seed, augment=True,
                           cache=cache / f'train_{tag}_n{opts.train_pairs}.npz' if cache else None,
                           **common)
    val = mine_simulated(val_seeds, config, seed=opts.seed + 1, augment=False,
                         cache=cache / f'val_{tag}_n{opts.val_pairs}.npz' if cache else None,
                         **common)
    return train, val


def train(opts: TrainOptions, *, data: Optional[tuple[MinedPatches, MinedPatches]] = None) -> dict:
    """Train the preset's 3DCCN; writes the best weights to opts.output, a CSV log and a plot."""
    import torch

    from vrhcf_core.registrar import build_network
    from vrhcf_core.weights import load_weights, save_weights

    config = RegistrationConfig.preset(opts.preset)
    if opts.input_transform is not None:
        config = config.with_stage(network={'input_transform': opts.input_transform})
    if opts.pooling is not None:
        config = config.with_stage(network={'pooling': opts.pooling})
    if opts.normalization is not None:  # e.g. the retrained MSN-vs-sphere ablation
        config = config.with_stage(voxel_grid={'normalization': opts.normalization})
    if config.descriptor.kind != 'network':
        raise ValueError(f'preset: {opts.preset!r} has no network to train')
    device = resolve_device(opts.device)
    torch.manual_seed(opts.seed)
    start_time = time.perf_counter()
    train_set, val_set = data if data is not None else _simulated_datasets(opts, config)
    LOGGER.info('training patches %d, validation patches %d', len(train_set), len(val_set))

    model = build_network(config).to(device)
    first_epoch, best = 0, -1.0
    if opts.resume:
        meta = load_weights(model, opts.resume)
        first_epoch = int(meta.get('epoch', 0))
        best = float(meta.get('val_IR', -1.0))
    optimizer = torch.optim.Adam(model.parameters(), lr=opts.lr)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=opts.lr_halve_every,
                                                gamma=0.5)
    for _ in range(first_epoch):
        scheduler.step()

    output = Path(opts.output)
    output.parent.mkdir(parents=True, exist_ok=True)
    log_path = output.with_suffix('.csv')
    history = []
    baseline = evaluate_patch_matching(
        describe_grids(None, val_set.source, device='cpu'),
        describe_grids(None, val_set.target, device='cpu'), val_set.positions, val_set.group)
    rng = np.random.default_rng(opts.seed)
    source_t = torch.from_numpy(train_set.source)
    target_t = torch.from_numpy(train_set.target)
    positions_t = torch.from_numpy(train_set.positions)
    steps_per_epoch = len(_pair_batches(train_set.group, opts.batch_size, rng))
    if opts.max_steps_per_epoch:
        steps_per_epoch = min(steps_per_epoch, opts.max_steps_per_epoch)
    if steps_per_epoch < 1:
        raise ValueError(f'training data: {len(train_set)} patches is less than one batch of '
                         f'{opts.batch_size}')
    from tqdm import tqdm

    for epoch in range(first_epoch, opts.epochs):
        model.train()
        batches = _pair_batches(train_set.group, opts.batch_size, rng)[:steps_per_epoch]
        losses = []
        bar = tqdm(batches, desc=f'epoch {epoch + 1}/{opts.epochs}',
                   disable=not opts.progress, file=sys.stderr, leave=False)
        for idx in bar:
            idx = torch.from_numpy(idx)
            anchor = model(source_t[idx].to(device))
            positive = model(target_t[idx].to(device))
            loss, pos_d, neg_d = hardest_contrastive_loss(anchor, positive,
                                                          positions_t[idx].to(device))
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            losses.append(float(loss.detach()))
            bar.set_postfix(loss=f'{np.mean(losses[-20:]):.4f}')
        scheduler.step()
        model.eval()
        val = evaluate_patch_matching(describe_grids(model, val_set.source, device=device),
                                      describe_grids(model, val_set.target, device=device),
                                      val_set.positions, val_set.group)
        row = {'epoch': epoch + 1, 'loss': float(np.mean(losses)),
               'lr': optimizer.param_groups[0]['lr'], 'val_FMR': val['FMR'],
               'val_IR': val['IR'], 'val_top1': val['top1'],
               'elapsed_s': time.perf_counter() - start_time}
        history.append(row)
        print(f'epoch {row["epoch"]}: loss {row["loss"]:.4f}  val IR {val["IR"]:.3f}  '
              f'FMR {val["FMR"]:.3f}  top1 {val["top1"]:.3f}', file=sys.stderr)
        _append_csv(log_path, row)
        if val['IR'] > best:
            best = val['IR']
            save_weights(model.cpu(), output, metadata={
                'preset': opts.preset, 'epoch': epoch + 1, 'val_IR': val['IR'],
                'val_FMR': val['FMR'], 'val_top1': val['top1'], 'train_patches': len(train_set),
                'val_patches': len(val_set), 'seed': opts.seed, 'trained_by': 'vrhcf train',
                'input_transform': config.network.input_transform,
                'normalization': config.voxel_grid.normalization,
                'pooling': config.network.pooling,
            })
            model.to(device)
    summary = {'best_val_IR': best, 'handcrafted_val': baseline, 'history': history,
               'wall_time_s': time.perf_counter() - start_time, 'device': device,
               'output': str(output)}
    output.with_suffix('.json').write_text(json.dumps(summary, indent=2) + '\n',
                                           encoding='utf-8')
    if history:
        _plot_history(history, baseline, output.with_suffix('.png'))
    return summary


def _pair_batches(group: np.ndarray, batch_size: int, rng: np.random.Generator) -> list:
    """Batches drawn within one pair each, in random order.

    Negatives from other scenes are easy; the hard ones (another wall corner, another chair leg
    of the same room) come from the same pair, and that is what matching at test time faces.
    """
    batches = []
    for g in np.unique(group):
        idx = rng.permutation(np.flatnonzero(group == g))
        batches += [idx[i:i + batch_size] for i in range(0, len(idx) - batch_size + 1,
                                                         batch_size)]
    order = rng.permutation(len(batches))
    return [batches[i] for i in order]


def _append_csv(path: Path, row: dict) -> None:
    new = not path.exists()
    with open(path, 'a', newline='', encoding='utf-8') as handle:
        writer = csv.DictWriter(handle, fieldnames=list(row))
        if new:
            writer.writeheader()
        writer.writerow(row)


def _plot_history(history: list, baseline: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    epochs = [r['epoch'] for r in history]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    ax1.plot(epochs, [r['loss'] for r in history], marker='o')
    ax1.set_xlabel('epoch')
    ax1.set_ylabel('hardest contrastive loss')
    ax1.grid(alpha=0.3)
    for key, label in (('val_IR', 'IR'), ('val_FMR', 'FMR'), ('val_top1', 'top-1')):
        ax2.plot(epochs, [r[key] for r in history], marker='o', label=f'3DCCN {label}')
    ax2.axhline(baseline['IR'], color='k', ls='--', lw=0.8, label='handcrafted IR')
    ax2.set_xlabel('epoch')
    ax2.set_ylabel('held-out patch matching')
    ax2.set_ylim(0, 1)
    ax2.grid(alpha=0.3)
    ax2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def add_arguments(parser) -> None:
    """`vrhcf train` options."""
    parser.add_argument('--preset', default='fast', help='fast | paper')
    parser.add_argument('--epochs', type=int, default=20)
    parser.add_argument('--batch-size', type=int, default=64)
    parser.add_argument('--lr', type=float, default=1e-3)
    parser.add_argument('--train-pairs', type=int, default=120, help='simulated training pairs')
    parser.add_argument('--val-pairs', type=int, default=24, help='held-out simulated pairs')
    parser.add_argument('--keypoints', type=int, default=256, help='patches mined per pair')
    parser.add_argument('--data', default=None, help='cache folder for mined patches')
    parser.add_argument('--output', default='weights.safetensors')
    parser.add_argument('--device', default='auto')
    parser.add_argument('--resume', default=None, help='weights file to continue from')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--max-steps-per-epoch', type=int, default=0)
    parser.add_argument('--threads', type=int, default=1, help='torch CPU threads')
    parser.add_argument('--pooling', default=None, choices=('lat_lon', 'longitude'),
                        help="override the preset's network pooling")
    parser.add_argument('--normalization', default=None, choices=('msn', 'sphere'),
                        help="override the preset's grid normalization (ablation training)")
    parser.add_argument('--workers', type=int, default=1,
                        help='processes that simulate and mine the training pairs')
    parser.add_argument('--input-transform', default=None, choices=('none', 'sqrt'),
                        help="override the preset's network input transform")


def run(args) -> int:
    import torch

    # One thread: on a shared 2-core machine torch's default 2 threads run many times slower.
    torch.set_num_threads(max(1, args.threads))
    opts = TrainOptions(preset=args.preset, epochs=args.epochs, batch_size=args.batch_size,
                        lr=args.lr, train_pairs=args.train_pairs, val_pairs=args.val_pairs,
                        keypoints_per_pair=args.keypoints, seed=args.seed, device=args.device,
                        output=Path(args.output), data_dir=Path(args.data) if args.data else None,
                        resume=Path(args.resume) if args.resume else None,
                        max_steps_per_epoch=args.max_steps_per_epoch,
                        input_transform=args.input_transform, workers=max(1, args.workers),
                        normalization=args.normalization, pooling=args.pooling)
    summary = train(opts)
    print(json.dumps({k: v for k, v in summary.items() if k != 'history'}, indent=2))
    return 0 if math.isfinite(summary['best_val_IR']) else 1
