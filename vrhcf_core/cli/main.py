"""`vrhcf` command line: register files, simulate data, evaluate, benchmark, train.

Results go to stdout / JSON, progress and timings to stderr. Bad input exits non-zero with one
clear line; a registration that did not converge is still a result (exit 0).
"""
from __future__ import annotations

import argparse
from collections.abc import Sequence
import json
import logging
from pathlib import Path
import sys

__all__ = ['main']

EXIT_BAD_INPUT = 2


def _add_common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--preset', default=None,
                        help="fast | lite | outdoor | paper | handcrafted (default: outdoor when "
                             "both clouds are street-scale, else this machine's, as `vrhcf "
                             "info` prints it: fast where its bf16 twin runs or on a GPU, "
                             "else lite)")
    parser.add_argument('--config', default=None, metavar='FILE',
                        help='YAML/JSON overrides of the preset: {stage: {field: value}} or '
                             '{"stage.field": value} (RegistrationConfig field names)')
    parser.add_argument('--set', action='append', default=[], metavar='STAGE.FIELD=VALUE',
                        dest='overrides',
                        help='override one field, after --config (repeatable): '
                             '--set keypoints.num_keypoints=1000 --set pose.icp_refine=false')
    parser.add_argument('--device', default='auto', help='auto | cpu | cuda[:N]')
    parser.add_argument('--weights', default=None, help='3DCCN weights (.safetensors)')
    parser.add_argument('--seed', type=int, default=None, help='random seed (determinism)')
    parser.add_argument('--threads', type=int, default=0,
                        help="torch CPU threads (0 = torch's default; 1 is often faster on a "
                             'small shared CPU)')


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='vrhcf', description=__doc__.splitlines()[0])
    parser.add_argument('-v', '--verbose', action='store_true', help='debug logging')
    sub = parser.add_subparsers(dest='command', required=True)

    reg = sub.add_parser('register', help='register SOURCE into the frame of TARGET')
    reg.add_argument('source', help='source cloud (.ply .pcd .npy .xyz .txt)')
    reg.add_argument('target', help='target cloud (.ply .pcd .npy .xyz .txt)')
    _add_common(reg)
    reg.add_argument('--output', default=None, help='write result JSON here')
    reg.add_argument('--plot', default=None, help='write a PNG of the alignment here')
    reg.add_argument('--gt', default=None, help='ground-truth 4x4 T_target_source text file')

    for name in ('simulate', 'eval', 'bench', 'train', 'fit-confidence', 'info'):
        module = _SUBCOMMANDS.get(name)
        if module is not None:
            __import__(module, fromlist=['add_arguments']).add_arguments(
                sub.add_parser(name, help=_HELP[name]))
    return parser


_HELP = {
    'simulate': 'write simulated cross-source pairs in the 3DCSR layout',
    'eval': 'evaluate a method on a dataset (3DCSR, 3DMatch, pair list, bag)',
    'bench': 'the fixed benchmark suite: presets, baselines and ablations side by side',
    'train': 'train the 3DCCN descriptor and write safetensors weights',
    'fit-confidence': 'fit the calibrated confidence model of a preset (reliability report)',
    'info': 'this CPU, torch build and chosen kernels, and a 10 s self-benchmark (bug reports)',
}
# Subcommands living in their own modules (each exposes add_arguments(parser) and run(args)).
_SUBCOMMANDS: dict[str, str] = {
    'eval': 'vrhcf_core.cli.eval',
    'train': 'vrhcf_core.cli.train',
    'bench': 'vrhcf_core.cli.bench',
    'simulate': 'vrhcf_core.cli.simulate',
    'fit-confidence': 'vrhcf_core.cli.fit_confidence',
    'info': 'vrhcf_core.cli.info',
}


def _fail(message: str) -> int:
    print(f'vrhcf: error: {message}', file=sys.stderr)
    return EXIT_BAD_INPUT


def _make_registrar(args):
    from vrhcf_core.config import RegistrationConfig
    from vrhcf_core.registrar import Registrar, default_preset

    if args.threads > 0:
        import torch

        torch.set_num_threads(args.threads)
    preset = args.preset or default_preset()
    config = RegistrationConfig.preset(preset)
    if args.config:
        config = config.with_overrides(_read_overrides(args.config))
    if args.overrides:
        config = config.with_overrides(RegistrationConfig.parse_overrides(args.overrides))
    if args.seed is not None:
        config = config.with_overrides({'seed': args.seed})
    return Registrar(config, device=args.device, weights=args.weights)


def _read_overrides(path: str) -> dict:
    import yaml

    try:
        data = yaml.safe_load(Path(path).read_text(encoding='utf-8'))
    except OSError as exc:
        raise ValueError(f'--config {path}: cannot read it ({exc.strerror})') from exc
    except yaml.YAMLError as exc:
        raise ValueError(f'--config {path}: not YAML/JSON ({exc})') from exc
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ValueError(f'--config {path}: expected a mapping of stages, got '
                         f'{type(data).__name__}')
    return data


def _register(args) -> int:
    from vrhcf_core.eval.metrics import RESULT_JSON_NAMES, pair_record
    from vrhcf_core.io import read_matrix, read_point_cloud
    from vrhcf_core.kernels import machine_summary
    from vrhcf_core.preprocess import sanitize_points

    try:
        source = sanitize_points(read_point_cloud(args.source), name=args.source)
        target = sanitize_points(read_point_cloud(args.target), name=args.target)
        T_gt = read_matrix(args.gt) if args.gt else None
    except ValueError as exc:
        return _fail(str(exc))
    from vrhcf_core.preprocess import STREET_SCALE_RULE, both_street_scale, street_scale_note

    chosen = ''
    if args.preset is None and both_street_scale(source, target):
        # the machine's default preset is sized for rooms; street scans get `outdoor`'s lengths
        args.preset = 'outdoor'
        chosen = (f'both clouds are street-scale ({STREET_SCALE_RULE}): preset outdoor (name '
                  f'--preset to choose another)')
    try:
        registrar = _make_registrar(args)
    except ValueError as exc:
        return _fail(str(exc))
    if chosen:
        print(chosen, file=sys.stderr)
    print(f'registering {len(source)} -> {len(target)} points with preset '
          f'{registrar.config.name!r} on {registrar.device}', file=sys.stderr)
    # a named preset only: the machine's default meets no street pair (it became outdoor)
    note = '' if args.preset is None or chosen else street_scale_note(source, target,
                                                                      registrar.config)
    if note:
        print(f'note: {note} (--preset outdoor)', file=sys.stderr)
    result = registrar.register(source, target)
    report = result.summary()
    report['num_correspondences'] = int(result.num_correspondences)
    report['config'] = registrar.config.to_dict()  # what produced this result
    report['machine'] = machine_summary()  # the CPU the timings come from
    if T_gt is not None:
        record = pair_record(result.transformation, T_gt)
        report.update({RESULT_JSON_NAMES.get(key, key): value for key, value in record.items()})
    timings = ', '.join(f'{k} {v * 1000:.0f} ms' for k, v in result.timings.items())
    print(f'timings: {timings}', file=sys.stderr)
    if not result.converged:
        print(f'not converged: {result.message}', file=sys.stderr)
    text = json.dumps(report, indent=2)
    if args.output:
        Path(args.output).parent.mkdir(parents=True, exist_ok=True)
        Path(args.output).write_text(text + '\n', encoding='utf-8')
    print(text)
    if args.plot:
        from vrhcf_core.eval.plotting import plot_registration

        plot_registration(source, target, result, args.plot, T_gt=T_gt,
                          title=f'{Path(args.source).name} -> {Path(args.target).name}')
        print(f'wrote {args.plot}', file=sys.stderr)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = _build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format='%(levelname)s %(name)s: %(message)s', stream=sys.stderr)
    if args.command == 'register':
        return _register(args)
    module = __import__(_SUBCOMMANDS[args.command], fromlist=['run'])
    try:
        return int(module.run(args) or 0)
    except ValueError as exc:
        return _fail(str(exc))


if __name__ == '__main__':
    sys.exit(main())
