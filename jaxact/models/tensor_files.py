"""Readers and writers for the tensor files that checkpoints come in, torch-free.

* ``.safetensors``: read and written with the ``safetensors`` package (its numpy API), so written files are
  byte for byte what ``safetensors`` (and so LeRobot) writes. BF16 tensors are read through ``ml_dtypes``'
  ``bfloat16`` numpy dtype (which ``safetensors`` uses once ``ml_dtypes`` is imported) and widened to float32,
  exactly; ``write_safetensors`` writes ``ml_dtypes.bfloat16`` arrays as BF16.
* ``.pth`` / ``.pt`` written by ``torch.save`` (the zip format of torch >= 1.6), which ``safetensors`` does not
  read: ``<archive>/data.pkl`` is a pickle whose persistent ids name raw little-endian storages
  ``<archive>/data/<key>``. A restricted ``pickle.Unpickler`` rebuilds tensors with numpy and refuses every
  global outside a short allow-list, so a malicious file cannot run code. Resources are capped by what the file
  declares: a storage is read as exactly the bytes its persistent id declares (numel x itemsize), which its zip
  entry must declare too; a tensor view may not hold more elements than its storage (a stride-0 view of one
  element cannot ask for gigabytes); and everything read, storages and tensors, stays within ``max_expansion``
  times the file's size on disk (``torch.save`` stores storages uncompressed, so a real checkpoint reads about
  its own size; a zip bomb is refused before it is inflated). The legacy (pre-1.6, non-zip) format is refused
  with a clear error.

Everything returns ``dict[str, np.ndarray]`` (C-contiguous copies, never views into the file). Floating tensors
holding NaN are refused with an error naming them (``allow_nan=True`` reads them anyway): a checkpoint with NaN
weights is reported, never served.
"""

from __future__ import annotations

import collections
import os
import pickle
import zipfile
from pathlib import Path

import ml_dtypes  # registers numpy's "bfloat16" dtype, as which safetensors' numpy API reads BF16 tensors
import numpy as np
from safetensors import SafetensorError, safe_open
from safetensors.numpy import save_file

from jaxact.files import atomic_write

__all__ = [
    "TensorFileError",
    "check_no_nan",
    "read_safetensors",
    "read_safetensors_metadata",
    "write_safetensors",
    "read_torch_state_dict",
    "read_tensor_file",
]

BFLOAT16 = np.dtype(ml_dtypes.bfloat16)


class TensorFileError(ValueError):
    """A tensor file that is missing, malformed or of an unsupported kind (the message names the file)."""


def check_no_nan(tensors: dict[str, np.ndarray], source: str) -> None:
    """Raise ``TensorFileError`` naming every floating tensor of ``tensors`` that holds NaN values."""
    bad = []
    for name, array in tensors.items():
        if array.dtype.kind == "f" or array.dtype == BFLOAT16:
            count = int(np.count_nonzero(np.isnan(array)))
            if count:
                bad.append(f"{name} ({count} of {array.size} values)")
    if bad:
        raise TensorFileError(
            f"{source}: NaN values in {len(bad)} tensor(s): {', '.join(bad[:4])}{' ...' if len(bad) > 4 else ''}; "
            "a checkpoint with NaN weights is refused (pass allow_nan=True to read it anyway)"
        )


# --------------------------------------------------------------------------------------------- safetensors

# dtypes read and written (safetensors names); others (complex, float8, ...) are refused with the tensor's name.
_ST_DTYPES = {"F64", "F32", "F16", "BF16", "I64", "I32", "I16", "I8", "U64", "U32", "U16", "U8", "BOOL"}
_WRITABLE_KINDS = {"f", "i", "u", "b"}


def read_safetensors(path: str | os.PathLike, *, allow_nan: bool = False) -> dict[str, np.ndarray]:
    """All tensors of a ``.safetensors`` file as numpy arrays (BF16 is widened to float32, exactly)."""
    path = Path(path)
    if not path.is_file():
        raise TensorFileError(f"{path}: no such safetensors file")
    tensors: dict[str, np.ndarray] = {}
    try:
        with safe_open(path, framework="np") as handle:
            for name in handle.keys():
                dtype_name = handle.get_slice(name).get_dtype()
                if dtype_name not in _ST_DTYPES:
                    raise TensorFileError(f"{path}: tensor {name!r} has unsupported dtype {dtype_name!r}; expected "
                                          f"one of {sorted(_ST_DTYPES)}")
                array = handle.get_tensor(name)
                array = array.astype(np.float32) if dtype_name == "BF16" else np.array(array, order="C", copy=True)
                tensors[name] = array
    except SafetensorError as err:
        raise TensorFileError(f"{path}: not a valid safetensors file ({err})") from None
    if not allow_nan:
        check_no_nan(tensors, str(path))
    return tensors


def read_safetensors_metadata(path: str | os.PathLike) -> dict[str, str]:
    """The ``__metadata__`` string map of a ``.safetensors`` file ({} when absent)."""
    path = Path(path)
    if not path.is_file():
        raise TensorFileError(f"{path}: no such safetensors file")
    try:
        with safe_open(path, framework="np") as handle:
            return dict(handle.metadata() or {})
    except SafetensorError as err:
        raise TensorFileError(f"{path}: not a valid safetensors file ({err})") from None


def write_safetensors(
    path: str | os.PathLike, tensors: dict[str, np.ndarray], metadata: dict[str, str] | None = None
) -> None:
    """Write ``tensors`` to ``path`` with ``safetensors.numpy.save_file`` (the file is replaced atomically).

    ``metadata`` becomes the header's ``__metadata__`` (absent when empty, as LeRobot writes its files).
    """
    path = Path(path)
    arrays = {}
    for name, value in tensors.items():
        array = np.asarray(value, order="C")  # save_file reads each array's raw buffer: it must be C-contiguous
        if (array.dtype.kind not in _WRITABLE_KINDS or array.dtype.itemsize > 8) and array.dtype != BFLOAT16:
            raise TensorFileError(f"{path}: cannot write tensor {name!r} of dtype {array.dtype} to safetensors")
        arrays[str(name)] = array
    try:
        atomic_write(path, lambda tmp: save_file(
            arrays, tmp, metadata={str(k): str(v) for k, v in metadata.items()} if metadata else None))
    except (SafetensorError, ValueError, TypeError) as err:
        raise TensorFileError(f"{path}: cannot write safetensors ({err})") from None


# ------------------------------------------------------------------------------------------- torch .pth

_TORCH_STORAGE_DTYPES = {
    "DoubleStorage": np.dtype("<f8"),
    "FloatStorage": np.dtype("<f4"),
    "HalfStorage": np.dtype("<f2"),
    "BFloat16Storage": np.dtype("<u2"),  # bit patterns, widened to float32 after the rebuild
    "LongStorage": np.dtype("<i8"),
    "IntStorage": np.dtype("<i4"),
    "ShortStorage": np.dtype("<i2"),
    "CharStorage": np.dtype("i1"),
    "ByteStorage": np.dtype("u1"),
    "BoolStorage": np.dtype("?"),
}
_READ_CHUNK_BYTES = 1 << 20


def _bfloat16_to_float32(raw: np.ndarray) -> np.ndarray:
    """uint16 bit patterns of bfloat16 -> float32 (exact)."""
    return (raw.astype(np.uint32) << 16).view(np.float32)


class _StorageType:
    """Stands in for ``torch.FloatStorage`` & co. inside the unpickler."""

    def __init__(self, name: str):
        self.name = name
        self.dtype = _TORCH_STORAGE_DTYPES[name]


class _Budget:
    """The bytes a read may allocate: ``max_expansion`` x the file's size on disk (storages and tensors)."""

    def __init__(self, path: Path, max_expansion: float):
        self.path = path
        self.file_bytes = path.stat().st_size
        self.limit = int(max_expansion * self.file_bytes)
        self.max_expansion = max_expansion
        self.used = 0

    def take(self, nbytes: int, what: str) -> None:
        if self.used + nbytes > self.limit:
            raise TensorFileError(
                f"{self.path}: {what} would bring what this file expands to past {self.used + nbytes} bytes, more "
                f"than max_expansion={self.max_expansion:g} x its {self.file_bytes} bytes on disk (torch.save stores "
                "storages uncompressed, so a real checkpoint reads about its own size); refusing to inflate it"
            )
        self.used += nbytes


class _Storage:
    def __init__(self, key: str, array: np.ndarray, bfloat16: bool):
        self.key = key
        self.array = array
        self.bfloat16 = bfloat16


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, handle, path: Path, archive: zipfile.ZipFile, prefix: str, byteorder: str, budget: _Budget):
        super().__init__(handle)
        self._path = path
        self._archive = archive
        self._prefix = prefix
        self._byteorder = byteorder
        self._budget = budget
        self._storages: dict[str, _Storage] = {}
        self._views: dict[tuple, np.ndarray] = {}

    def find_class(self, module: str, name: str):
        if module == "torch" and name in _TORCH_STORAGE_DTYPES:
            return _StorageType(name)
        allowed = {
            ("collections", "OrderedDict"): collections.OrderedDict,
            ("torch._utils", "_rebuild_tensor_v2"): self._rebuild_tensor_v2,
            ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
            ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter_with_state,
        }
        try:
            return allowed[(module, name)]
        except KeyError:
            raise TensorFileError(
                f"{self._path}: refusing to unpickle global {module}.{name}; only tensors in (ordered) dicts, lists "
                "and tuples (a state_dict) are supported"
            ) from None

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage" and isinstance(pid[1], _StorageType)
                and isinstance(pid[2], str) and isinstance(pid[4], int) and not isinstance(pid[4], bool)):
            raise TensorFileError(f"{self._path}: unsupported persistent id {pid!r} (expected a torch storage)")
        _, storage_type, key, _location, numel = pid
        if key not in self._storages:
            self._storages[key] = self._read_storage(storage_type, key, numel)
        storage = self._storages[key]
        if storage.array.dtype.newbyteorder("<") != storage_type.dtype.newbyteorder("<") \
                or storage.array.size != numel:
            raise TensorFileError(f"{self._path}: storage {key!r} is named as {numel} x {storage_type.name} and as "
                                  f"{storage.array.size} x {storage.array.dtype} in data.pkl")
        return storage

    def _read_storage(self, storage_type: _StorageType, key: str, numel: int) -> _Storage:
        """Exactly the ``numel`` elements data.pkl declares, which the zip entry must declare as well."""
        member = f"{self._prefix}data/{key}"
        try:
            info = self._archive.getinfo(member)
        except KeyError:
            raise TensorFileError(f"{self._path}: storage {member!r} named in data.pkl is missing") from None
        dtype = storage_type.dtype if self._byteorder == "little" else storage_type.dtype.newbyteorder(">")
        if numel < 0:
            raise TensorFileError(f"{self._path}: storage {member!r} declares {numel} elements")
        nbytes = numel * dtype.itemsize
        if info.file_size != nbytes:
            raise TensorFileError(
                f"{self._path}: storage {member!r} is declared as {numel} x {storage_type.name} ({nbytes} bytes) in "
                f"data.pkl but as {info.file_size} bytes by its zip entry"
            )
        self._budget.take(nbytes, f"storage {member!r} ({nbytes} bytes)")
        raw = bytearray()
        with self._archive.open(info) as handle:  # zipfile never yields more than the entry's declared size
            while len(raw) < nbytes:
                chunk = handle.read(min(_READ_CHUNK_BYTES, nbytes - len(raw)))
                if not chunk:
                    break
                raw += chunk
        if len(raw) != nbytes:
            raise TensorFileError(f"{self._path}: storage {member!r} holds {len(raw)} bytes, expected {nbytes}")
        array = np.frombuffer(bytes(raw), dtype=dtype).astype(dtype.newbyteorder("="))
        return _Storage(key, array, bfloat16=storage_type.name == "BFloat16Storage")

    def _rebuild_tensor_v2(self, storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None,
                           metadata=None):
        if not isinstance(storage, _Storage):
            raise pickle.UnpicklingError(f"_rebuild_tensor_v2 expects a storage, got {type(storage).__name__}")
        try:
            offset = int(storage_offset)
            size, stride = tuple(int(s) for s in size), tuple(int(s) for s in stride)
        except (TypeError, ValueError):
            raise pickle.UnpicklingError(f"tensor view of storage {storage.key!r} has a malformed offset, size or "
                                         f"stride ({storage_offset!r}, {size!r}, {stride!r})") from None
        flat = storage.array
        view_key = (storage.key, offset, size, stride)
        if view_key in self._views:  # the same view twice (tied weights): one array, allocated once
            return self._views[view_key]
        numel = int(np.prod(size, dtype=object)) if size else 1
        bad = (len(size) != len(stride) or offset < 0 or any(n < 0 for n in size) or any(s < 0 for s in stride))
        if not bad and numel:
            last = offset + sum((n - 1) * s for n, s in zip(size, stride))
            bad = last >= flat.size
        if bad or numel > flat.size:
            raise pickle.UnpicklingError(
                f"tensor view (offset {offset}, size {size}, stride {stride}) of {numel} elements does not fit its "
                f"storage {storage.key!r} of {flat.size} elements (a view may not hold more elements than its storage)"
            )
        self._budget.take(numel * (4 if storage.bfloat16 else flat.itemsize), f"tensor of shape {size}")
        if size:
            itemsize = flat.itemsize
            view = np.lib.stride_tricks.as_strided(flat[offset:], shape=size,
                                                   strides=tuple(s * itemsize for s in stride), writeable=False)
        else:
            view = flat[offset]
        array = np.array(view, order="C", copy=True)
        if storage.bfloat16:
            array = _bfloat16_to_float32(array)
        self._views[view_key] = array
        return array


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None):
    return data


def _rebuild_parameter_with_state(data, requires_grad=False, backward_hooks=None, state=None):
    return data


def read_torch_state_dict(path: str | os.PathLike, *, allow_nan: bool = False,
                          max_expansion: float = 16.0) -> dict[str, np.ndarray]:
    """The tensors of a ``torch.save``d state dict (zip format), flattened to ``{"a.b.c": array}``.

    A checkpoint that wraps its weights (``{"state_dict": {...}}`` or ``{"model": {...}}``) is unwrapped.
    ``max_expansion``: the most bytes the read may allocate (storages plus tensors), as a multiple of the file's
    size on disk.
    """
    path = Path(path)
    if not path.is_file():
        raise TensorFileError(f"{path}: no such torch checkpoint file")
    if not zipfile.is_zipfile(path):
        raise TensorFileError(
            f"{path}: not a zip-format torch checkpoint (the legacy pre-1.6 torch.save format and plain pickles are "
            "not supported; re-save it with torch.save(state_dict, path) or convert it to .safetensors)"
        )
    budget = _Budget(path, max_expansion)
    try:
        archive = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as err:
        raise TensorFileError(f"{path}: not a readable zip archive ({err})") from None
    with archive:
        names = archive.namelist()
        pickles = [n for n in names if n == "data.pkl" or n.endswith("/data.pkl")]
        if len(pickles) != 1:
            raise TensorFileError(f"{path}: expected exactly one data.pkl in the archive, found {pickles}")
        prefix = pickles[0][: -len("data.pkl")]
        byteorder = "little"
        if f"{prefix}byteorder" in names:
            byteorder = archive.read(f"{prefix}byteorder")[:16].decode("ascii", "replace").strip()
            if byteorder not in ("little", "big"):
                raise TensorFileError(f"{path}: unknown byteorder {byteorder!r}")
        pickle_info = archive.getinfo(pickles[0])
        budget.take(pickle_info.file_size, f"data.pkl ({pickle_info.file_size} bytes)")
        with archive.open(pickle_info) as handle:
            try:
                obj = _RestrictedUnpickler(handle, path, archive, prefix, byteorder, budget).load()
            except TensorFileError:
                raise
            except Exception as err:  # a corrupt pickle raises many kinds of errors
                raise TensorFileError(f"{path}: cannot unpickle data.pkl ({type(err).__name__}: {err})") from None
    if isinstance(obj, dict) and set(obj) & {"state_dict", "model"} and not any(
        isinstance(v, np.ndarray) for v in obj.values()
    ):
        obj = obj.get("state_dict", obj.get("model"))
    flat: dict[str, np.ndarray] = {}

    def visit(prefix: str, value, depth: int = 0) -> None:
        if depth > 100:
            raise TensorFileError(f"{path}: the checkpoint nests containers more than 100 deep")
        if isinstance(value, np.ndarray):
            flat[prefix] = value
        elif isinstance(value, dict):
            for key, item in value.items():
                visit(f"{prefix}.{key}" if prefix else str(key), item, depth + 1)
        elif isinstance(value, (list, tuple)):
            for index, item in enumerate(value):
                visit(f"{prefix}.{index}" if prefix else str(index), item, depth + 1)
        # Other plain values (ints, strings, None: e.g. "_metadata" versions) carry no tensors.

    visit("", obj)
    if not flat:
        raise TensorFileError(f"{path}: the checkpoint contains no tensors")
    if not allow_nan:
        check_no_nan(flat, str(path))
    return flat


def read_tensor_file(path: str | os.PathLike, *, allow_nan: bool = False) -> dict[str, np.ndarray]:
    """Read a ``.safetensors`` or torch ``.pth``/``.pt``/``.bin`` file by its suffix."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".safetensors":
        return read_safetensors(path, allow_nan=allow_nan)
    if suffix in (".pth", ".pt", ".bin", ".ckpt"):
        return read_torch_state_dict(path, allow_nan=allow_nan)
    raise TensorFileError(f"{path}: unsupported weights file suffix {suffix!r}; expected .safetensors or .pth")
