"""Torch-free readers and writers for the tensor files that checkpoints come in.

* ``.safetensors``: a tiny own parser and writer (format: an 8-byte little-endian header length, a JSON header
  ``{name: {"dtype", "shape", "data_offsets": [begin, end]}, "__metadata__": {str: str}}`` and one byte buffer).
  Written files follow the reference implementation's layout (names sorted, header padded with spaces to a
  multiple of 8 bytes, tensors laid out in name order), so LeRobot and ``safetensors`` read them.
* ``.pth`` / ``.pt`` written by ``torch.save`` (the zip format of torch >= 1.6): ``<archive>/data.pkl`` is a
  pickle whose persistent ids name raw little-endian storages ``<archive>/data/<key>``. A restricted
  ``pickle.Unpickler`` rebuilds tensors with numpy and refuses every global outside a short allow-list, so a
  malicious file cannot run code. The legacy (pre-1.6, non-zip) format is refused with a clear error.

Everything returns ``dict[str, np.ndarray]`` (C-contiguous copies, never views into the file).
"""

from __future__ import annotations

import collections
import json
import os
import pickle
import struct
import zipfile
from pathlib import Path

import numpy as np

__all__ = [
    "TensorFileError",
    "read_safetensors",
    "read_safetensors_metadata",
    "write_safetensors",
    "read_torch_state_dict",
    "read_tensor_file",
]


class TensorFileError(ValueError):
    """A tensor file that is missing, malformed or of an unsupported kind (the message names the file)."""


# --------------------------------------------------------------------------------------------- safetensors

_ST_DTYPES = {
    "F64": np.dtype("<f8"),
    "F32": np.dtype("<f4"),
    "F16": np.dtype("<f2"),
    "I64": np.dtype("<i8"),
    "I32": np.dtype("<i4"),
    "I16": np.dtype("<i2"),
    "I8": np.dtype("i1"),
    "U8": np.dtype("u1"),
    "U16": np.dtype("<u2"),
    "U32": np.dtype("<u4"),
    "U64": np.dtype("<u8"),
    "BOOL": np.dtype("?"),
}
_ST_NAMES_BY_KIND = {(dtype.kind, dtype.itemsize): name for name, dtype in _ST_DTYPES.items()}
_MAX_HEADER_BYTES = 100_000_000


def _bfloat16_to_float32(raw: np.ndarray) -> np.ndarray:
    """uint16 bit patterns of bfloat16 -> float32 (exact)."""
    return (raw.astype(np.uint32) << 16).view(np.float32)


def _read_safetensors_header(path: Path, blob: bytes) -> tuple[dict, int]:
    if len(blob) < 8:
        raise TensorFileError(f"{path}: not a safetensors file (only {len(blob)} bytes, expected an 8-byte header length)")
    (header_len,) = struct.unpack("<Q", blob[:8])
    if header_len > _MAX_HEADER_BYTES or 8 + header_len > len(blob):
        raise TensorFileError(f"{path}: not a safetensors file (header length {header_len} exceeds the file size {len(blob)})")
    try:
        header = json.loads(blob[8 : 8 + header_len].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise TensorFileError(f"{path}: safetensors header is not valid UTF-8 JSON ({err})") from None
    if not isinstance(header, dict):
        raise TensorFileError(f"{path}: safetensors header must be a JSON object, got {type(header).__name__}")
    return header, 8 + header_len


def read_safetensors(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """All tensors of a ``.safetensors`` file as numpy arrays (BF16 is widened to float32)."""
    path = Path(path)
    if not path.is_file():
        raise TensorFileError(f"{path}: no such safetensors file")
    blob = path.read_bytes()
    header, data_start = _read_safetensors_header(path, blob)
    data = memoryview(blob)[data_start:]
    tensors: dict[str, np.ndarray] = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        try:
            dtype_name, shape, (begin, end) = info["dtype"], tuple(int(s) for s in info["shape"]), info["data_offsets"]
        except (KeyError, TypeError, ValueError):
            raise TensorFileError(f"{path}: tensor {name!r} has a malformed header entry {info!r}") from None
        if dtype_name == "BF16":
            dtype = np.dtype("<u2")
        elif dtype_name in _ST_DTYPES:
            dtype = _ST_DTYPES[dtype_name]
        else:
            raise TensorFileError(f"{path}: tensor {name!r} has unsupported dtype {dtype_name!r}")
        count = int(np.prod(shape, dtype=np.int64))
        if not (0 <= begin <= end <= len(data)) or end - begin != count * dtype.itemsize:
            raise TensorFileError(
                f"{path}: tensor {name!r} data_offsets {[begin, end]} do not fit shape {list(shape)} of {dtype_name} "
                f"in a {len(data)}-byte buffer"
            )
        array = np.frombuffer(data[begin:end], dtype=dtype, count=count).reshape(shape)
        array = _bfloat16_to_float32(array) if dtype_name == "BF16" else array.astype(dtype.newbyteorder("="))
        tensors[name] = np.array(array, order="C", copy=True)
    return tensors


def read_safetensors_metadata(path: str | os.PathLike) -> dict[str, str]:
    """The ``__metadata__`` string map of a ``.safetensors`` file ({} when absent)."""
    path = Path(path)
    with open(path, "rb") as handle:
        head = handle.read(8)
        if len(head) < 8:
            raise TensorFileError(f"{path}: not a safetensors file")
        (header_len,) = struct.unpack("<Q", head)
        blob = head + handle.read(min(header_len, _MAX_HEADER_BYTES))
    header, _ = _read_safetensors_header(path, blob)
    return dict(header.get("__metadata__", {}))


def write_safetensors(
    path: str | os.PathLike, tensors: dict[str, np.ndarray], metadata: dict[str, str] | None = None
) -> None:
    """Write ``tensors`` to ``path`` in the safetensors format (the file is replaced atomically)."""
    path = Path(path)
    header: dict[str, object] = {}
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    chunks = []
    offset = 0
    for name in sorted(tensors):
        array = np.asarray(tensors[name])
        dtype_name = _ST_NAMES_BY_KIND.get((array.dtype.kind, array.dtype.itemsize))
        if dtype_name is None:
            raise TensorFileError(f"{path}: cannot write tensor {name!r} of dtype {array.dtype} to safetensors")
        array = array.astype(_ST_DTYPES[dtype_name], copy=False)
        raw = array.tobytes(order="C")
        header[name] = {"dtype": dtype_name, "shape": list(array.shape), "data_offsets": [offset, offset + len(raw)]}
        chunks.append(raw)
        offset += len(raw)
    header_bytes = json.dumps(header, separators=(",", ":")).encode("utf-8")
    header_bytes += b" " * (-len(header_bytes) % 8)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as handle:
        handle.write(struct.pack("<Q", len(header_bytes)))
        handle.write(header_bytes)
        for raw in chunks:
            handle.write(raw)
    os.replace(tmp, path)


# ------------------------------------------------------------------------------------------- torch .pth

_TORCH_STORAGE_DTYPES = {
    "DoubleStorage": np.dtype("<f8"),
    "FloatStorage": np.dtype("<f4"),
    "HalfStorage": np.dtype("<f2"),
    "BFloat16Storage": np.dtype("<u2"),  # widened to float32 after the rebuild
    "LongStorage": np.dtype("<i8"),
    "IntStorage": np.dtype("<i4"),
    "ShortStorage": np.dtype("<i2"),
    "CharStorage": np.dtype("i1"),
    "ByteStorage": np.dtype("u1"),
    "BoolStorage": np.dtype("?"),
}


class _StorageType:
    """Stands in for ``torch.FloatStorage`` & co. inside the unpickler."""

    def __init__(self, name: str):
        self.name = name
        self.dtype = _TORCH_STORAGE_DTYPES[name]


class _Storage:
    def __init__(self, array: np.ndarray, bfloat16: bool):
        self.array = array
        self.bfloat16 = bfloat16


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None, metadata=None):
    if not isinstance(storage, _Storage):
        raise pickle.UnpicklingError(f"_rebuild_tensor_v2 expects a storage, got {type(storage).__name__}")
    size, stride = tuple(int(s) for s in size), tuple(int(s) for s in stride)
    flat = storage.array
    if size:
        last = storage_offset + sum((n - 1) * s for n, s in zip(size, stride)) if all(size) else storage_offset
        if storage_offset < 0 or (all(size) and last >= flat.size) or any(s < 0 for s in stride):
            raise pickle.UnpicklingError(
                f"tensor view (offset {storage_offset}, size {size}, stride {stride}) exceeds its storage of "
                f"{flat.size} elements"
            )
        itemsize = flat.itemsize
        view = np.lib.stride_tricks.as_strided(
            flat[storage_offset:], shape=size, strides=tuple(s * itemsize for s in stride), writeable=False
        )
    else:
        if not 0 <= storage_offset < flat.size:
            raise pickle.UnpicklingError(f"scalar tensor offset {storage_offset} exceeds its storage of {flat.size}")
        view = flat[storage_offset]
    array = np.array(view, order="C", copy=True)
    if storage.bfloat16:
        array = _bfloat16_to_float32(array)
    return array


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None):
    return data


def _rebuild_parameter_with_state(data, requires_grad=False, backward_hooks=None, state=None):
    return data


_ALLOWED_GLOBALS = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter_with_state,
}


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, handle, path: Path, archive: zipfile.ZipFile, prefix: str, byteorder: str):
        super().__init__(handle)
        self._path = path
        self._archive = archive
        self._prefix = prefix
        self._byteorder = byteorder
        self._storages: dict[str, _Storage] = {}

    def find_class(self, module: str, name: str):
        if module == "torch" and name in _TORCH_STORAGE_DTYPES:
            return _StorageType(name)
        try:
            return _ALLOWED_GLOBALS[(module, name)]
        except KeyError:
            raise TensorFileError(
                f"{self._path}: refusing to unpickle global {module}.{name}; only tensors in (ordered) dicts, lists "
                "and tuples (a state_dict) are supported"
            ) from None

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage" and isinstance(pid[1], _StorageType)):
            raise TensorFileError(f"{self._path}: unsupported persistent id {pid!r} (expected a torch storage)")
        _, storage_type, key, _location, numel = pid
        if key not in self._storages:
            member = f"{self._prefix}data/{key}"
            try:
                raw = self._archive.read(member)
            except KeyError:
                raise TensorFileError(f"{self._path}: storage {member!r} named in data.pkl is missing") from None
            dtype = storage_type.dtype if self._byteorder == "little" else storage_type.dtype.newbyteorder(">")
            if len(raw) < int(numel) * dtype.itemsize:
                raise TensorFileError(
                    f"{self._path}: storage {member!r} holds {len(raw)} bytes, expected {numel} x {dtype.itemsize}"
                )
            array = np.frombuffer(raw, dtype=dtype, count=int(numel)).astype(dtype.newbyteorder("="))
            self._storages[key] = _Storage(array, bfloat16=storage_type.name == "BFloat16Storage")
        return self._storages[key]


def read_torch_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The tensors of a ``torch.save``d state dict (zip format), flattened to ``{"a.b.c": array}``.

    A checkpoint that wraps its weights (``{"state_dict": {...}}`` or ``{"model": {...}}``) is unwrapped.
    """
    path = Path(path)
    if not path.is_file():
        raise TensorFileError(f"{path}: no such torch checkpoint file")
    if not zipfile.is_zipfile(path):
        raise TensorFileError(
            f"{path}: not a zip-format torch checkpoint (the legacy pre-1.6 torch.save format and plain pickles are "
            "not supported; re-save it with torch.save(state_dict, path) or convert it to .safetensors)"
        )
    with zipfile.ZipFile(path) as archive:
        pickles = [n for n in archive.namelist() if n == "data.pkl" or n.endswith("/data.pkl")]
        if len(pickles) != 1:
            raise TensorFileError(f"{path}: expected exactly one data.pkl in the archive, found {pickles}")
        prefix = pickles[0][: -len("data.pkl")]
        byteorder = "little"
        if f"{prefix}byteorder" in archive.namelist():
            byteorder = archive.read(f"{prefix}byteorder").decode("ascii").strip()
            if byteorder not in ("little", "big"):
                raise TensorFileError(f"{path}: unknown byteorder {byteorder!r}")
        with archive.open(pickles[0]) as handle:
            try:
                obj = _RestrictedUnpickler(handle, path, archive, prefix, byteorder).load()
            except TensorFileError:
                raise
            except Exception as err:  # a corrupt pickle raises many kinds of errors
                raise TensorFileError(f"{path}: cannot unpickle data.pkl ({type(err).__name__}: {err})") from None
    if isinstance(obj, dict) and set(obj) & {"state_dict", "model"} and not any(
        isinstance(v, np.ndarray) for v in obj.values()
    ):
        obj = obj.get("state_dict", obj.get("model"))
    flat: dict[str, np.ndarray] = {}

    def visit(prefix: str, value) -> None:
        if isinstance(value, np.ndarray):
            flat[prefix] = value
        elif isinstance(value, dict):
            for key, item in value.items():
                visit(f"{prefix}.{key}" if prefix else str(key), item)
        elif isinstance(value, (list, tuple)):
            for index, item in enumerate(value):
                visit(f"{prefix}.{index}" if prefix else str(index), item)
        # Other plain values (ints, strings, None: e.g. "_metadata" versions) carry no tensors.

    visit("", obj)
    if not flat:
        raise TensorFileError(f"{path}: the checkpoint contains no tensors")
    return flat


def read_tensor_file(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a ``.safetensors`` or torch ``.pth``/``.pt``/``.bin`` file by its suffix."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".safetensors":
        return read_safetensors(path)
    if suffix in (".pth", ".pt", ".bin", ".ckpt"):
        return read_torch_state_dict(path)
    raise TensorFileError(f"{path}: unsupported weights file suffix {suffix!r}; expected .safetensors or .pth")
