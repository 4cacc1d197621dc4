"""CPU-specific fast paths, each chosen by measuring it on this CPU against the float32 path.

A kernel that is fast on one CPU can be many times slower on another: torch's int8 matmul
(`torch._int_mm`) ran SC2 5x faster than float32 on a CPU with AMX and VNNI, and 33x slower on
an AVX2-only one (1104 against 33 ms at n = 900, one thread), where oneDNN has no int8 kernel
for it. So no fast path is taken because the CPU claims a feature. At first use, each one is
run against its float32 counterpart on a small input of the shape it will see: it is taken
only if it gives the same result (exactly, or within the stated tolerance) and is at least
`MIN_SPEEDUP` times faster. float32 is the default whenever a probe is not conclusive.

Choices are cached per process and, unless ``VRHCF_KERNEL_CACHE=off``, on disk
(``$XDG_CACHE_HOME/vrhcf/kernels.json``, keyed by CPU model and flags, torch version and the
kernel's shape key), and each is logged once at INFO. ``VRHCF_KERNELS`` overrides the probes:
``fp32`` (every kernel on its float32 path) or ``name=path,...`` (``sc2=fp32,network=bf16``).

`cpu_info` describes the machine; benchmarks print it next to every figure (`machine_summary`)
and `vrhcf info` prints it with the choices and a short self-benchmark.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
import hashlib
import json
import logging
import os
from pathlib import Path
import platform
import threading
import time

__all__ = ['KernelChoice', 'MIN_SPEEDUP', 'bf16_supported', 'choices', 'choose', 'cpu_info',
           'forced_choice', 'machine_record', 'machine_summary', 'reset', 'time_ms']

LOGGER = logging.getLogger(__name__)
MIN_SPEEDUP = 1.2  # a fast path must beat float32 by this factor (timing noise is ~10 %)
# ISA features that decide which kernels exist (x86 /proc/cpuinfo names; 'asimd' etc. on ARM)
ISA_FLAGS = ('sse4_2', 'avx', 'avx2', 'fma', 'f16c', 'avx512f', 'avx512bw', 'avx512vl',
             'avx512_vnni', 'avx_vnni', 'avx512_bf16', 'avx512_fp16', 'amx_tile', 'amx_bf16',
             'amx_int8', 'asimd', 'asimddp', 'sve', 'sve2', 'bf16', 'i8mm')
_LOCK = threading.RLock()
_CHOICES: dict[str, KernelChoice] = {}  # key -> choice, this process
_CPU: dict | None = None


@dataclass(frozen=True)
class KernelChoice:
    """The path a kernel runs on, and why."""

    kernel: str  # 'sc2', 'network', 'network_fused_relu'
    key: str  # the kernel and its probe's shape
    path: str  # the chosen path: the fast one ('int8', 'bf16', 'fused') or 'fp32'
    fast_path: str  # the candidate that was probed
    fast_ms: float | None  # probe time of the fast path (None: not run)
    fp32_ms: float | None  # probe time of the safe path (float32 / the separate ops)
    reason: str  # 'faster', 'not faster', 'unsupported', 'disagrees', 'forced', ...
    source: str = 'probe'  # 'probe' | 'disk cache' | 'VRHCF_KERNELS'

    def describe(self) -> str:
        timing = ''
        if self.fast_ms is not None and self.fp32_ms is not None:
            timing = (f' ({self.fast_path} {self.fast_ms:.2f} ms, safe {self.fp32_ms:.2f} ms, '
                      f'{self.fp32_ms / max(self.fast_ms, 1e-9):.2f}x)')
        return f'{self.key}: {self.path} [{self.reason}, {self.source}]{timing}'


def _proc_cpuinfo() -> dict[str, str]:
    fields: dict[str, str] = {}
    try:
        text = Path('/proc/cpuinfo').read_text()
    except OSError:
        return fields
    for line in text.splitlines():
        if not line.strip():
            if fields:
                break  # the first processor is enough
            continue
        name, _, value = line.partition(':')
        fields.setdefault(name.strip().lower(), value.strip())
    return fields


def cpu_info() -> dict:
    """This machine as a bug report needs it: CPU model, ISA features, cores, torch build."""
    global _CPU
    with _LOCK:
        if _CPU is not None:
            return dict(_CPU)
        import torch

        fields = _proc_cpuinfo()
        model = (fields.get('model name') or fields.get('hardware') or fields.get('cpu model')
                 or platform.processor() or platform.machine())
        flags = set((fields.get('flags') or fields.get('features') or '').split())
        try:
            capability = torch.backends.cpu.get_cpu_capability()
        except (AttributeError, RuntimeError):
            capability = 'unknown'
        mkldnn_bf16 = bf16_supported()
        _CPU = {
            'model': model,
            'machine': platform.machine(),
            'logical_cpus': os.cpu_count(),
            'usable_cpus': len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity')
            else os.cpu_count(),
            'isa': [flag for flag in ISA_FLAGS if flag in flags],
            'torch': torch.__version__,
            'torch_cpu_capability': capability,
            'torch_threads': torch.get_num_threads(),
            'mkldnn': bool(torch.backends.mkldnn.is_available()),
            'mkldnn_bf16': mkldnn_bf16,
            'mkl': bool(torch.backends.mkl.is_available()),
            'env': {name: os.environ[name] for name in (
                'ONEDNN_MAX_CPU_ISA', 'ATEN_CPU_CAPABILITY', 'FBGEMM_ENABLE_INSTRUCTIONS',
                'OMP_NUM_THREADS', 'VRHCF_KERNELS',
                'OPENBLAS_CORETYPE') if name in os.environ},
        }
        return dict(_CPU)


def bf16_supported() -> bool:
    """True where oneDNN runs bfloat16 convolutions natively on this CPU (whether they are also
    faster is the network probe's to measure: `inference.fuse_for_inference`)."""
    import torch

    try:
        return bool(torch.backends.mkldnn.is_available()
                    and torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def machine_summary() -> str:
    """One line: CPU model, ISA features, torch version and threads, the kernels chosen so far."""
    info = cpu_info()
    import torch

    chosen = ', '.join(f'{c.key}={c.path}' for c in choices()) or 'none chosen yet'
    env = ''.join(f', {k}={v}' for k, v in info['env'].items())
    return (f"CPU {info['model']} ({info['usable_cpus']} usable of {info['logical_cpus']}), "
            f"ISA {' '.join(info['isa']) or 'n/a'}; torch {info['torch']} "
            f"({info['torch_cpu_capability']}, {torch.get_num_threads()} threads, bf16 "
            f"{'yes' if info['mkldnn_bf16'] else 'no'}){env}; kernels: {chosen}")


def machine_record() -> dict:
    """`cpu_info` and the kernel choices so far, for a benchmark's JSON output."""
    return {'cpu': cpu_info(), 'kernels': [asdict(choice) for choice in choices()]}


_CODE_DIRS = ('vrhcf_core', 'vrhcf_ros', 'msg_adapters', 'benchmarks', 'setup.py')


def source_commit() -> str:
    """The git commit of the vrhcf source that runs ('+dirty' when the tracked files of its
    packages differ from it; documents do not count), or 'unknown' outside a git checkout (an
    installed copy): for reports that say which code made them."""
    import subprocess

    root = Path(__file__).resolve().parents[1]
    if not (root / '.git').exists():  # an installed copy, even one inside a checkout's .venv
        return 'unknown'
    try:
        head = subprocess.run(['git', '-C', str(root), 'rev-parse', 'HEAD'], check=True,
                              capture_output=True, text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(['git', '-C', str(root), 'status', '--porcelain',
                                '--untracked-files=no', '--', *_CODE_DIRS], check=True,
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return 'unknown'
    return head + ('+dirty' if dirty else '')


def choices() -> list[KernelChoice]:
    """Every kernel choice made in this process so far."""
    with _LOCK:
        return list(_CHOICES.values())


def reset() -> None:
    """Forget this process's choices (tests; the disk cache is left alone)."""
    with _LOCK:
        _CHOICES.clear()


def forced_choice(kernel: str) -> str | None:
    """The path ``VRHCF_KERNELS`` forces for `kernel` ('safe' for every kernel's safe path
    when it says ``fp32``), or None."""
    value = os.environ.get('VRHCF_KERNELS', '').strip()
    if not value:
        return None
    if value in ('fp32', 'safe'):
        return 'safe'
    for item in value.split(','):
        name, _, path = item.partition('=')
        if name.strip() == kernel and path.strip():
            return path.strip()
    return None


def _cache_file() -> Path | None:
    setting = os.environ.get('VRHCF_KERNEL_CACHE', '').strip()
    if setting.lower() in ('off', '0', 'no', 'false'):
        return None
    if setting and setting.lower() not in ('on', '1', 'yes', 'true'):
        return Path(setting)
    base = os.environ.get('XDG_CACHE_HOME') or os.path.join(os.path.expanduser('~'), '.cache')
    return Path(base) / 'vrhcf' / 'kernels.json'


def _machine_key() -> str:
    info = cpu_info()
    text = json.dumps([info['model'], info['isa'], info['torch'],
                       info['torch_cpu_capability'], info['mkldnn_bf16'], info['env']])
    return hashlib.sha1(text.encode()).hexdigest()[:16]


def _read_cache(key: str) -> KernelChoice | None:
    path = _cache_file()
    if path is None:
        return None
    try:
        entry = json.loads(path.read_text()).get(_machine_key(), {}).get(key)
        return KernelChoice(**{**entry, 'source': 'disk cache'}) if entry else None
    except (OSError, ValueError, TypeError):
        return None


def _write_cache(choice: KernelChoice) -> None:
    path = _cache_file()
    if path is None:
        return
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError):
            data = {}
        data.setdefault(_machine_key(), {})[choice.key] = asdict(choice)
        tmp = path.with_suffix(f'.{os.getpid()}.tmp')
        tmp.write_text(json.dumps(data, indent=1))
        os.replace(tmp, path)
    except OSError as exc:  # a read-only home must not stop a registration
        LOGGER.debug('kernel cache %s not written: %s', path, exc)


def time_ms(function: Callable[[], object], *, repeats: int = 3,
            budget_ms: float | None = None) -> float:
    """Best of `repeats` runs of `function` after one warm-up, in ms; stops early once a run
    exceeds `budget_ms` (a path that slow has lost)."""
    function()
    best = float('inf')
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        best = min(best, (time.perf_counter() - start) * 1e3)
        if budget_ms is not None and best > budget_ms:
            break
    return best


def choose(kernel: str, key: str, fast_path: str,
           probe: Callable[[], tuple[float | None, float | None, str]], *,
           safe_path: str = 'fp32', min_speedup: float = MIN_SPEEDUP) -> KernelChoice:
    """The path for `kernel` at `key`: forced, cached, or measured now by `probe`.

    `probe()` returns ``(fast_ms, safe_ms, problem)``: the two timings, and a non-empty
    `problem` ('unsupported', 'disagrees ...') when the fast path must not be used. The fast
    path is chosen only when there is no problem and it is `min_speedup` times faster than
    `safe_path` (float32, or for an exact fusion the separate ops).
    """
    with _LOCK:
        if key in _CHOICES:
            return _CHOICES[key]
        forced = forced_choice(kernel)
        if forced == 'safe':
            forced = safe_path
        if forced is not None and forced not in (fast_path, safe_path):
            LOGGER.warning('VRHCF_KERNELS: %s has no path %r (only %r or %r); measuring',
                           kernel, forced, fast_path, safe_path)
            forced = None
        if forced is not None:
            choice = KernelChoice(kernel, key, forced, fast_path, None, None, 'forced',
                                  'VRHCF_KERNELS')
        else:
            choice = _read_cache(key)
            if choice is None:
                try:
                    fast_ms, fp32_ms, problem = probe()
                except Exception as exc:  # noqa: BLE001 - any failure of a fast path means fp32
                    fast_ms, fp32_ms, problem = None, None, f'probe failed: {exc}'
                if problem:
                    path, reason = safe_path, problem
                elif fast_ms is not None and fp32_ms is not None and \
                        fast_ms * min_speedup <= fp32_ms:
                    path, reason = fast_path, 'faster'
                else:
                    path, reason = safe_path, 'not faster'
                choice = KernelChoice(kernel, key, path, fast_path, fast_ms, fp32_ms, reason)
                if not reason.startswith('probe failed'):  # a failure says nothing of the CPU
                    _write_cache(choice)
        _CHOICES[key] = choice
        LOGGER.info('kernel %s', choice.describe())
        return choice
