"""Training the 3DCCN descriptor (`vrhcf train`): the loop, schedule and checkpointing.

Loss and schedule as SpinNet / the paper: hardest-in-batch contrastive loss on L2 distances of
unit descriptors, batch 64, Adam lr 1e-3 halved every 5 epochs. Validation on held-out scenes
reports feature-match recall (FMR: share of held-out pairs whose descriptor nearest-neighbour
matches have inlier ratio > 0.05), the mean inlier ratio (IR) and top-1 patch accuracy. The best
checkpoint by validation IR is kept; training resumes from a weights file and its metadata.
Data comes from `vrhcf_core.training.mining`, the loss from `vrhcf_core.training.loss`.
"""
from __future__ import annotations

import csv
from dataclasses import dataclass
import hashlib
import json
import logging
from pathlib import Path
import sys
import time

import numpy as np

from vrhcf_core.config import PRESETS, RegistrationConfig
from vrhcf_core.descriptors import resolve_device
from vrhcf_core.eval.scans import find_scans
from vrhcf_core.training.loss import (
    describe_grids,
    distillation_loss,
    evaluate_patch_matching,
    hardest_contrastive_loss,
)
from vrhcf_core.training.mining import MinedPatches, mine_scans, mine_simulated
from vrhcf_core.voxelization import normalize_grid

__all__ = ['TrainOptions', 'data_description', 'train']

LOGGER = logging.getLogger(__name__)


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
    data_dir: Path | None = None  # cache folder for mined patches
    resume: Path | None = None
    scenarios: tuple[str, ...] = ('kinect-lidar', 'kinect-sfm')
    max_steps_per_epoch: int = 0  # 0 = whole epoch (smoke tests cap it)
    progress: bool = True
    input_transform: str | None = None  # override the preset's network.input_transform
    workers: int = 1  # processes that simulate and mine the training pairs
    normalization: str | None = None  # override voxel_grid.normalization ('msn' | 'sphere')
    pooling: str | None = None  # override network.pooling ('lat_lon' | 'longitude')
    # simulated pairs drawn with partial overlap (make_pair(..., overlap=sim_partial_overlap))
    sim_partial_share: float = 0.5
    sim_partial_overlap: tuple[float, float] = (0.1, 0.6)
    # real-scan-derived pairs (vrhcf_core.eval.scans, training split only) mixed in
    real_root: Path | None = None
    real_variants: tuple[str, ...] = ('density', 'sfm', 'lidar')
    real_pairs_per_scan: int = 8  # per (scan, variant), training
    real_val_pairs_per_scan: int = 1  # per (scan, variant), validation (other pair indices)
    real_overlap: tuple[float, float] = (0.1, 0.7)
    # knowledge distillation: a trained teacher network (weights of `teacher_preset`, on the
    # same grid) whose descriptors the student also regresses (loss.distillation_loss)
    distill_from: Path | None = None
    teacher_preset: str = 'fast'
    distill_weight: float = 1.0


def _file_digest(path: Path) -> str:
    digest = hashlib.sha1()
    with open(path, 'rb') as handle:
        for block in iter(lambda: handle.read(1 << 20), b''):
            digest.update(block)
    return digest.hexdigest()


def _data_key(fields: dict) -> str:
    """Short digest of everything that changes a mined set (part of its cache file name)."""
    text = json.dumps(fields, sort_keys=True, default=str)
    return hashlib.sha1(text.encode('utf-8')).hexdigest()[:12]


def _real_scans(opts: TrainOptions) -> list[Path]:
    if opts.real_root is None:
        return []
    scans = find_scans(opts.real_root, split='train')
    held = [p.stem for p in find_scans(opts.real_root, split='heldout')]
    if held:
        LOGGER.info('real scans held out for evaluation, not trained on: %s', ', '.join(held))
    if not scans:
        raise ValueError(f'--real: no training-split scans (.npy/.pcd/.ply) under '
                         f'{opts.real_root}')
    return scans


def data_description(opts: TrainOptions) -> dict:
    """What the training data is made of (weights metadata; no machine paths)."""
    scans = _real_scans(opts)
    return {'sim_train_pairs': opts.train_pairs, 'sim_val_pairs': opts.val_pairs,
            'sim_scenarios': ','.join(opts.scenarios),
            'sim_partial_share': opts.sim_partial_share,
            'sim_partial_overlap': list(opts.sim_partial_overlap),
            'real_scans': ','.join(p.stem for p in scans),
            'real_variants': ','.join(opts.real_variants) if scans else '',
            'real_pairs_per_scan': opts.real_pairs_per_scan if scans else 0,
            'real_val_pairs_per_scan': opts.real_val_pairs_per_scan if scans else 0,
            'real_overlap': list(opts.real_overlap) if scans else []}


def _training_data(opts: TrainOptions, config: RegistrationConfig):
    """(train, validation) MinedPatches: simulated rooms, plus the real scans' training split.

    Training and validation rooms come from disjoint seed ranges; real validation pairs are
    other pair indices of the training-split scans (held-out scans are never read). Each mined
    set is cached under a name holding a digest of everything that changes it.

    Grids are mined and cached unnormalized and normalized here with the preset's method, so
    the MSN network and its sphere-normalization ablation train on one mined set.
    """
    method = config.voxel_grid.normalization
    config = config.with_stage(voxel_grid={'normalization': 'none'})
    train_seeds = range(1000 + opts.seed * 100_000, 1000 + opts.seed * 100_000 + opts.train_pairs)
    val_seeds = range(900_000 + opts.seed * 1000, 900_000 + opts.seed * 1000 + opts.val_pairs)
    cache = Path(opts.data_dir) if opts.data_dir else None
    vg = config.voxel_grid
    norm = '_raw'  # unnormalized grids (any normalization is applied after loading)
    # presets that mine the same grids (fast and its distilled lite) share one cached set
    mined_as = _mined_as(config)
    grid = {'preset': mined_as, 'grid': [vg.num_radial, vg.num_latitude, vg.num_longitude],
            'normalization': vg.normalization, 'soft': vg.soft,
            'radius_m': config.patches.radius_m, 'num_points': config.patches.num_points,
            'keypoints': opts.keypoints_per_pair, 'seed': opts.seed}
    tag = (f'{mined_as}_{vg.num_radial}x{vg.num_latitude}x{vg.num_longitude}{norm}'
           f'_k{opts.keypoints_per_pair}_s{opts.seed}_v2')
    if opts.sim_partial_share > 0.0:  # share 0 keeps the earlier cache names valid
        partial = {'share': opts.sim_partial_share, 'range': list(opts.sim_partial_overlap)}
        tag += f'_p{_data_key({**grid, **partial})}'

    def name(kind: str, count: int) -> Path | None:
        return cache / f'{kind}_{tag}_n{count}.npz' if cache else None

    common = dict(scenarios=opts.scenarios, num_keypoints=opts.keypoints_per_pair,
                  workers=opts.workers, progress=opts.progress,
                  partial_share=opts.sim_partial_share,
                  partial_overlap=opts.sim_partial_overlap)
    train = mine_simulated(train_seeds, config, seed=opts.seed, augment=True,
                           cache=name('train', opts.train_pairs), **common)
    val = mine_simulated(val_seeds, config, seed=opts.seed + 1, augment=False,
                         cache=name('val', opts.val_pairs), **common)
    scans = _real_scans(opts)
    if not scans:
        return _normalized(train, method), _normalized(val, method)
    real_key = _data_key({**grid, 'scans': {p.stem: _file_digest(p) for p in scans},
                          'variants': list(opts.real_variants),
                          'pairs': opts.real_pairs_per_scan,
                          'val_pairs': opts.real_val_pairs_per_scan,
                          'overlap': list(opts.real_overlap), 'version': 2})
    real = dict(variants=opts.real_variants, overlap=opts.real_overlap,
                num_keypoints=opts.keypoints_per_pair, workers=opts.workers,
                progress=opts.progress)
    real_train = mine_scans(scans, config, pairs_per_scan=opts.real_pairs_per_scan,
                            seed=opts.seed, augment=True, first_index=0,
                            group_offset=opts.train_pairs,
                            cache=cache / f'real_train_{real_key}.npz' if cache else None,
                            **real)
    real_val = mine_scans(scans, config, pairs_per_scan=opts.real_val_pairs_per_scan,
                          seed=opts.seed + 1, augment=False,
                          first_index=opts.real_pairs_per_scan,
                          group_offset=opts.val_pairs,
                          cache=cache / f'real_val_{real_key}.npz' if cache else None, **real)
    LOGGER.info('patches: simulated %d + real %d (training), %d + %d (validation)',
                len(train), len(real_train), len(val), len(real_val))
    return (_normalized(MinedPatches.concatenate([train, real_train]), method),
            _normalized(MinedPatches.concatenate([val, real_val]), method))


def _normalized(patches: MinedPatches, method: str) -> MinedPatches:
    return MinedPatches(normalize_grid(patches.source, method),
                        normalize_grid(patches.target, method), patches.positions,
                        patches.group)


def train(opts: TrainOptions, *, data: tuple[MinedPatches, MinedPatches] | None = None) -> dict:
    """Train the preset's 3DCCN; writes the best weights to opts.output, a CSV log and a plot."""
    import torch

    from vrhcf_core.network import network_for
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
    train_set, val_set = data if data is not None else _training_data(opts, config)
    LOGGER.info('training patches %d, validation patches %d', len(train_set), len(val_set))

    description = data_description(opts)
    # groups of real-scan pairs follow the simulated ones (mine_scans' group_offset)
    first_real_group = (opts.train_pairs if description['real_scans']
                        else int(train_set.group.max()) + 1)
    model = network_for(config).to(device)
    teacher_source = teacher_target = None
    if opts.distill_from:
        teacher_source, teacher_target = _teacher_descriptors(opts, config, train_set, device)
    first_epoch, best = 0, -1.0
    if opts.resume:
        meta = load_weights(model, opts.resume)
        done = int(meta.get('epoch', 0))
        if done < opts.epochs:  # an interrupted run: continue its schedule and its best
            first_epoch, best = done, float(meta.get('val_IR', -1.0))
        else:  # finished weights (e.g. the shipped ones): adapt them for opts.epochs more
            LOGGER.info('adapting %s (trained %d epochs) for %d epochs', opts.resume, done,
                        opts.epochs)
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
            if teacher_source is not None:
                loss = loss + opts.distill_weight * 0.5 * (
                    distillation_loss(anchor, teacher_source[idx].to(device))
                    + distillation_loss(positive, teacher_target[idx].to(device)))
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
                'resumed_from': Path(opts.resume).name if opts.resume else '',
                'distilled_from': Path(opts.distill_from).name if opts.distill_from else '',
                'distill_weight': opts.distill_weight if opts.distill_from else 0.0,
                'sim_patches': int(np.sum(train_set.group < first_real_group)),
                'real_patches': int(np.sum(train_set.group >= first_real_group)),
                **description,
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


def _grids_of(config: RegistrationConfig) -> tuple:
    """What decides a preset's grids: their shape, normalization and patch."""
    vg, pc = config.voxel_grid, config.patches
    return (vg.num_radial, vg.num_latitude, vg.num_longitude, vg.normalization, vg.soft,
            pc.radius_m, pc.num_points)


def _mined_as(config: RegistrationConfig) -> str:
    """Name of the first preset that mines what `config` mines (the grids, which are mined
    unnormalized, and the clouds' voxel sizes: mining.mine_pair), else `config.name`."""
    def mined(c: RegistrationConfig) -> tuple:
        raw = c.with_stage(voxel_grid={'normalization': 'none'})
        return (_grids_of(raw), c.source_preprocess.voxel_size_m, c.target_preprocess.voxel_size_m)

    for name, preset in PRESETS.items():
        if mined(preset) == mined(config):
            return name
    return config.name


def _teacher_descriptors(opts: TrainOptions, config: RegistrationConfig,
                         train_set: MinedPatches, device: str):
    """The teacher's float32 descriptors of every training patch (computed once)."""
    import torch

    from vrhcf_core.network import network_for
    from vrhcf_core.weights import load_weights

    teacher_config = RegistrationConfig.preset(opts.teacher_preset)
    if _grids_of(teacher_config) != _grids_of(config):
        raise ValueError(f'distill_from: the teacher preset {opts.teacher_preset!r} describes '
                         f'other grids {_grids_of(teacher_config)} than {config.name!r} '
                         f'{_grids_of(config)}; a student learns from a teacher on its own '
                         'grids')
    teacher = network_for(teacher_config)
    load_weights(teacher, opts.distill_from)
    teacher = teacher.to(device).eval()
    LOGGER.info('distilling from %s (%s preset)', opts.distill_from, opts.teacher_preset)
    return (torch.from_numpy(describe_grids(teacher, train_set.source, device=device)),
            torch.from_numpy(describe_grids(teacher, train_set.target, device=device)))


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
