"""Save and load 3DCCN weights as safetensors files, with clear errors for bad files.

Only safetensors are read: no pickle is ever unpickled. A file written by `save_weights` carries
its metadata as strings, plus a format version and the model's architecture signature as JSON,
so `load_weights` can say which architecture field differs before comparing tensors. Tensors are
loaded on the CPU; moving the model to a device is the caller's job.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
import re
from typing import Any

from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
import torch
from torch import nn

from vrhcf_core.errors import VrhcfError

__all__ = [
    'FORMAT_VERSION',
    'WeightsError',
    'has_shipped_weights',
    'load_weights',
    'save_weights',
    'shipped_weights_path',
]

FORMAT_VERSION = 1
FORMAT_KEY = 'vrhcf_format_version'
ARCHITECTURE_KEY = 'vrhcf_architecture'
WEIGHTS_DIR = Path(__file__).resolve().parent / 'weights'

_PRESET_NAME = re.compile(r'^[A-Za-z0-9][A-Za-z0-9_.-]*$')
# First bytes of pickles (protocol 2+) and of torch.save zip archives.
_PICKLE_MAGIC = (b'\x80', b'PK\x03\x04')
_MAX_LISTED = 5
_MAX_HEADER_BYTES = 100_000_000  # safetensors' own limit


class WeightsError(VrhcfError):
    """A weights file is missing, unreadable, not safetensors, or does not fit the model."""


def _signature(model: nn.Module) -> dict[str, Any] | None:
    signature = getattr(model, 'architecture_signature', None)
    return signature() if callable(signature) else None


def _stringify(value: Any) -> str:
    if isinstance(value, str):
        return value
    try:
        return json.dumps(value, sort_keys=True)
    except (TypeError, ValueError):
        return str(value)


def _listing(names: list[str]) -> str:
    shown = ', '.join(names[:_MAX_LISTED])
    more = len(names) - _MAX_LISTED
    return shown + (f' (+{more} more)' if more > 0 else '')


def save_weights(model: nn.Module, path: str | os.PathLike, *,
                 metadata: dict[str, Any] | None = None) -> Path:
    """Write `model.state_dict()` to a safetensors file at `path` and return the path.

    `metadata` values are stored as strings (non-strings as JSON where possible). The format
    version and the architecture signature are added under reserved keys. The file is written
    next to its destination and renamed into place, so a crash never leaves a half file.
    """
    path = Path(path)
    meta = {str(key): _stringify(value) for key, value in (metadata or {}).items()}
    meta[FORMAT_KEY] = str(FORMAT_VERSION)
    signature = _signature(model)
    if signature is not None:
        meta[ARCHITECTURE_KEY] = json.dumps(signature, sort_keys=True)
    # safetensors refuses shared or non-contiguous storage; state_dict tensors may be either.
    tensors = {name: tensor.detach().to('cpu').contiguous().clone()
               for name, tensor in model.state_dict().items()}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f'.{path.name}.tmp-{os.getpid()}')
    try:
        save_file(tensors, str(tmp), metadata=meta)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _read_metadata(path: Path) -> dict[str, str]:
    """The safetensors header's `__metadata__`, read without touching the tensor data."""
    with path.open('rb') as stream:
        head = stream.read(8)
        if len(head) < 8:
            raise WeightsError(f'weights file {path} is truncated or empty ({len(head)} bytes)')
        header_len = int.from_bytes(head, 'little')
        header = None
        if header_len <= min(path.stat().st_size - 8, _MAX_HEADER_BYTES):
            try:
                header = json.loads(stream.read(header_len))
            except (UnicodeDecodeError, json.JSONDecodeError):
                header = None
    if not isinstance(header, dict):
        if head.startswith(_PICKLE_MAGIC):
            raise WeightsError(
                f'weights file {path} looks like a pickle / torch.save checkpoint; only '
                f'.safetensors files are accepted (pickles are never loaded)')
        raise WeightsError(
            f'weights file {path} is not a valid safetensors file (unreadable header: '
            f'truncated, corrupt or another format)')
    metadata = header.get('__metadata__') or {}
    if not isinstance(metadata, dict):
        raise WeightsError(f'weights file {path} has a malformed __metadata__ entry')
    return {str(key): str(value) for key, value in metadata.items()}


def _check_architecture(path: Path, model: nn.Module, metadata: dict[str, str]) -> None:
    version = metadata.get(FORMAT_KEY)
    if version is not None and version != str(FORMAT_VERSION):
        raise WeightsError(
            f'weights file {path} has format version {version}; this vrhcf reads version '
            f'{FORMAT_VERSION}')
    stored_json = metadata.get(ARCHITECTURE_KEY)
    expected = _signature(model)
    if stored_json is None or expected is None:
        return  # no signature to compare; the tensor check below still applies
    try:
        stored = json.loads(stored_json)
    except json.JSONDecodeError as exc:
        raise WeightsError(f'weights file {path} has an unreadable {ARCHITECTURE_KEY}') from exc
    expected = json.loads(json.dumps(expected))  # tuples -> lists, as stored
    if stored != expected:
        fields = sorted(set(stored) | set(expected))
        diffs = [f'{field}: file {stored.get(field)!r} vs model {expected.get(field)!r}'
                 for field in fields if stored.get(field) != expected.get(field)]
        raise WeightsError(
            f'weights file {path} was saved for a different architecture; '
            + '; '.join(diffs))


def load_weights(model: nn.Module, path: str | os.PathLike) -> dict[str, str]:
    """Load a safetensors file written by `save_weights` into `model` (on CPU); return metadata.

    Raises WeightsError naming the path when the file is missing, truncated or corrupt, is not a
    safetensors file (a pickle, say), was saved for another architecture (naming the fields that
    differ), or its tensors do not match the model's (missing, unexpected, other shapes).
    """
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f'weights file {path} not found')
    try:
        metadata = _read_metadata(path)
        _check_architecture(path, model, metadata)
        tensors = load_file(str(path), device='cpu')
    except WeightsError:
        raise
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise WeightsError(f'weights file {path} is truncated or corrupt: {exc}') from exc

    expected = model.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    mismatched = sorted(f'{name} file {tuple(tensors[name].shape)} vs model '
                        f'{tuple(expected[name].shape)}'
                        for name in set(expected) & set(tensors)
                        if tensors[name].shape != expected[name].shape)
    problems = []
    if missing:
        problems.append(f'missing tensors {_listing(missing)}')
    if unexpected:
        problems.append(f'unexpected tensors {_listing(unexpected)}')
    if mismatched:
        problems.append(f'shape mismatch {_listing(mismatched)}')
    if problems:
        raise WeightsError(f'weights file {path} does not fit the model: ' + '; '.join(problems))
    with torch.no_grad():
        model.load_state_dict(tensors, strict=True)
    return metadata


def shipped_weights_path(preset: str) -> Path:
    """Where the package keeps the trained weights of `preset`: vrhcf_core/weights/<preset>."""
    if not isinstance(preset, str) or not _PRESET_NAME.match(preset):
        raise ValueError(f'preset must be a plain name such as "fast", got {preset!r}')
    return WEIGHTS_DIR / f'{preset}.safetensors'


def has_shipped_weights(preset: str) -> bool:
    """Whether the package ships trained weights for `preset`."""
    return shipped_weights_path(preset).is_file()
