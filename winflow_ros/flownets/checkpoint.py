"""Checkpoint files: a fixed header (magic, format version, payload length, SHA-256) then a torch payload.

The header lets a truncated, corrupted or foreign file be refused with a clear CheckpointError
before anything is unpickled; the payload is read with torch.load(weights_only=True), which builds
only tensors and plain containers, so loading a file never runs code from it. numpy arrays are
stored as tensors plus their dtype and come back as numpy arrays.

Files are written atomically: a temp file in the same directory, flushed and fsynced, then
os.replace onto the target (and the directory fsynced), so a crash leaves the old file or the new
one, never a half-written one.
"""
from __future__ import annotations

import hashlib
import io
import struct
from pathlib import Path
from typing import Any

import numpy as np
import torch

from winflow_common.atomic_file import atomic_write_bytes

MAGIC = b"WINFLOWNETS-CKPT"
FORMAT_VERSION = 1
_HEADER = struct.Struct(f"<{len(MAGIC)}sIQ32s")  # magic, version, payload length, sha256 of the payload
_NDARRAY_TAG = "__ndarray__"


class CheckpointError(ValueError):
    """A file that is not a readable checkpoint of this format (missing, truncated, corrupt, foreign)."""


def _encode(value: Any) -> Any:
    """numpy arrays -> tagged tensors, recursively; numpy scalars -> Python numbers."""
    if isinstance(value, np.ndarray):
        wide = value.astype(np.int64) if value.dtype in (np.uint16, np.uint32) else value
        return {_NDARRAY_TAG: torch.from_numpy(np.ascontiguousarray(wide)), "dtype": value.dtype.str}
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {key: _encode(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_encode(item) for item in value)
    return value


def _decode(value: Any) -> Any:
    if isinstance(value, dict):
        if _NDARRAY_TAG in value:
            return np.asarray(value[_NDARRAY_TAG].numpy(), dtype=np.dtype(value["dtype"]))
        return {key: _decode(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_decode(item) for item in value)
    return value


def write_checkpoint(path: str | Path, state: dict[str, Any]) -> None:
    """Serialise state (tensors, numpy arrays, plain containers) to path, atomically."""
    target = Path(path)
    buffer = io.BytesIO()
    torch.save(_encode(state), buffer)
    payload = buffer.getbuffer()  # a view: no second copy of a buffer-sized payload
    header = _HEADER.pack(MAGIC, FORMAT_VERSION, len(payload), hashlib.sha256(payload).digest())
    atomic_write_bytes(target, header, payload)


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The state written by write_checkpoint; CheckpointError with the reason for any other file."""
    try:
        with open(path, "rb") as stream:
            data = stream.read()
    except OSError as error:
        raise CheckpointError(f"{path}: cannot read checkpoint: {error.strerror or error}") from None
    if len(data) < _HEADER.size or not data.startswith(MAGIC):
        raise CheckpointError(f"{path}: not a WINFlowNets checkpoint (no {MAGIC.decode()} header)")
    _, version, length, digest = _HEADER.unpack_from(data)
    if version != FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {version}, this code reads version {FORMAT_VERSION}")
    payload = memoryview(data)[_HEADER.size:]
    if len(payload) != length:
        raise CheckpointError(f"{path}: truncated or padded checkpoint: {len(payload)} payload bytes, header says {length}")
    if hashlib.sha256(payload).digest() != digest:
        raise CheckpointError(f"{path}: corrupt checkpoint: the payload checksum does not match the header")
    stream = io.BytesIO(payload)
    del payload, data  # the stream holds the only copy from here on
    try:
        state = torch.load(stream, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 - any unpickling failure means the same thing to the caller
        raise CheckpointError(f"{path}: checkpoint payload cannot be read: {error}") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: checkpoint payload is a {type(state).__name__}, expected a dict")
    return _decode(state)
