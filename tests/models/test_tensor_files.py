"""Tensor files without torch: safetensors through the ``safetensors`` package (byte for byte what LeRobot writes),
and torch.save's zip format through a restricted unpickler that runs no code and allocates no more than the file
declares. Malicious files are built here, in a few KB each."""

import pickle
import struct
import zipfile
from pathlib import Path

import ml_dtypes
import numpy as np
import pytest
from safetensors.numpy import save as safetensors_save

from jaxact.models import torchvision_io
from jaxact.models.tensor_files import (
    TensorFileError,
    read_safetensors,
    read_safetensors_metadata,
    read_tensor_file,
    read_torch_state_dict,
    write_safetensors,
)

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
LEROBOT06 = FIXTURES / "act" / "lerobot06_tiny" / "pretrained_model"

# ---------------------------------------------------------------- a writer of torch.save's zip format (no torch)

_STORAGE_NAMES = {
    np.dtype("float32"): "FloatStorage",
    np.dtype("float64"): "DoubleStorage",
    np.dtype("float16"): "HalfStorage",
    np.dtype("int64"): "LongStorage",
    np.dtype("int32"): "IntStorage",
    np.dtype("uint8"): "ByteStorage",
    np.dtype("bool"): "BoolStorage",
}


def _unicode(text: str) -> bytes:
    raw = text.encode("utf-8")
    return b"X" + struct.pack("<I", len(raw)) + raw


def _int(value: int) -> bytes:
    return b"J" + struct.pack("<i", value)


def _int_tuple(values) -> bytes:
    return b")" if not values else b"(" + b"".join(_int(v) for v in values) + b"t"


_ORDERED_DICT = b"ccollections\nOrderedDict\n)R"


def tensor_pickle(storage_type: str, key: str, numel: int, offset: int, size, stride) -> bytes:
    """Pickle opcodes of one ``torch._utils._rebuild_tensor_v2(storage, offset, size, stride, ...)`` call."""
    body = b"ctorch._utils\n_rebuild_tensor_v2\n("
    body += b"(" + _unicode("storage") + f"ctorch\n{storage_type}\n".encode()
    body += _unicode(key) + _unicode("cpu") + _int(numel) + b"tQ"
    return body + _int(offset) + _int_tuple(size) + _int_tuple(stride) + b"\x89" + _ORDERED_DICT + b"tR"


def write_pth_archive(path, data_pkl: bytes, storages: dict, archive_name="archive",
                      compression=zipfile.ZIP_STORED) -> Path:
    """The zip torch.save writes: ``data.pkl``, ``byteorder``, ``data/<key>`` storages, ``version``."""
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr(f"{archive_name}/data.pkl", data_pkl, compress_type=zipfile.ZIP_STORED)
        archive.writestr(f"{archive_name}/byteorder", "little")
        for key, raw in storages.items():
            archive.writestr(f"{archive_name}/data/{key}", raw, compress_type=compression)
        archive.writestr(f"{archive_name}/version", "3\n")
        archive.writestr(f"{archive_name}/.data/serialization_id", "0123456789")
    return Path(path)


def write_torch_pth(path, tensors, views=None, archive_name="archive", extra_pickle=b"",
                    compression=zipfile.ZIP_STORED):
    """Write ``{name: array}`` as torch.save(OrderedDict) does: a stored zip with data.pkl + data/<key> storages.

    ``views`` maps extra names to ``(storage_name, offset, size, stride)``: tensors that share another tensor's
    storage (torch writes such views against the one storage). ``extra_pickle`` is spliced into the dict items.
    """
    storages = {}
    items = []
    for index, (name, array) in enumerate(tensors.items()):
        array = np.array(array, order="C")
        storages[name] = (str(index), array)
        items.append((name, name, 0, array.shape, tuple(s // array.itemsize for s in array.strides)))
    for name, (storage_name, offset, size, stride) in (views or {}).items():
        items.append((name, storage_name, offset, size, stride))
    body = bytearray(b"\x80\x02" + _ORDERED_DICT + b"(")
    for name, storage_name, offset, size, stride in items:
        key, array = storages[storage_name]
        body += _unicode(name) + tensor_pickle(_STORAGE_NAMES[array.dtype], key, array.size, offset, size, stride)
    body += extra_pickle + b"u"
    # torch's state_dict carries a `_metadata` attribute restored through BUILD.
    body += b"}" + _unicode("_metadata") + _ORDERED_DICT + b"(" + _unicode("") + b"}" + _unicode("version") + _int(1)
    body += b"s" + b"u" + b"s" + b"b."  # SETITEM version, SETITEMS "", SETITEM _metadata, BUILD, STOP
    raw = {key: array.astype(array.dtype.newbyteorder("<")).tobytes() for key, array in storages.values()}
    return write_pth_archive(path, bytes(body), raw, archive_name, compression)


def one_tensor_pth(path, tensor_opcodes: bytes, storages: dict, compression=zipfile.ZIP_STORED) -> Path:
    """A state dict {"w": <tensor_opcodes>} over ``storages``."""
    data_pkl = b"\x80\x02" + _ORDERED_DICT + b"(" + _unicode("w") + tensor_opcodes + b"u."
    return write_pth_archive(path, data_pkl, storages, compression=compression)


# ------------------------------------------------------------------------------------------------ torch .pth


def test_pth_reader_rebuilds_views_offsets_and_dtypes(tmp_path):
    base = np.arange(24, dtype=np.float32)
    path = tmp_path / "views.pth"
    write_torch_pth(
        path,
        {"base": base, "ints": np.array([[1, -2], [3, 4]], np.int64), "mask": np.array([True, False]),
         "half": np.array([0.5, -1.25], np.float16), "scalar": np.array(3.5, np.float64)},
        views={"transposed": ("base", 2, (3, 4), (1, 3)), "row": ("base", 5, (4,), (2,)),
               "tied": ("base", 0, (24,), (1,))},
        archive_name="resnet18-f37072fd",
    )
    tensors = read_torch_state_dict(path)
    np.testing.assert_array_equal(tensors["transposed"], base[2:14].reshape(4, 3).T)
    np.testing.assert_array_equal(tensors["row"], base[5:13:2])
    assert tensors["ints"].dtype == np.int64 and tensors["ints"][0, 1] == -2
    assert tensors["mask"].tolist() == [True, False]
    assert tensors["half"].dtype == np.float16 and tensors["scalar"].shape == ()
    assert tensors["transposed"].flags.c_contiguous
    assert tensors["tied"] is tensors["base"]  # the same view twice is one array, as torch shares it


def test_reads_files_written_by_real_torch_save():
    # Made by tests/fixtures/make_torch_pth_fixture.py with torch 2.11 (views sharing a storage, fp16, bf16,
    # bool, uint8, an int64 scalar, a Parameter, the state_dict _metadata; and a {"state_dict": ...} wrapping).
    folder = FIXTURES / "torch_pth"
    expected = dict(np.load(folder / "expected.npz"))
    for name in ("state_dict.pth", "wrapped.pth"):
        tensors = read_torch_state_dict(folder / name)
        assert sorted(tensors) == sorted(expected), name
        for key, want in expected.items():
            assert tensors[key].dtype == want.dtype and tensors[key].shape == want.shape, (name, key)
            np.testing.assert_array_equal(tensors[key], want, err_msg=f"{name}: {key}")
    assert read_torch_state_dict(folder / "state_dict.pth")["bfloat16"].dtype == np.float32
    with pytest.raises(TensorFileError, match=r"legacy\.pth: not a zip-format"):
        read_torch_state_dict(folder / "legacy.pth")


_STORAGE_PID = b"(" + _unicode("storage") + b"ctorch\nFloatStorage\n" + _unicode("0") + _unicode("cpu") + _int(2) + b"tQ"
MALICIOUS_PICKLES = {
    # GLOBAL + REDUCE: os.system("echo hacked")
    "global_os_system": (_unicode("x") + b"cos\nsystem\n(" + _unicode("echo hacked") + b"tR", r"os\.system"),
    # STACK_GLOBAL (protocol 4): builtins.eval("...")
    "stack_global_eval": (_unicode("x") + _unicode("builtins") + _unicode("eval") + b"\x93("
                          + _unicode("print('hacked')") + b"tR", r"builtins\.eval"),
    # INST: subprocess.Popen(["echo", "hacked"]) built by the INST opcode
    "inst_popen": (_unicode("x") + b"(" + _unicode("echo") + b"isubprocess\nPopen\n", r"subprocess\.Popen"),
    # OBJ: an object of an arbitrary class, built by the OBJ opcode
    "obj_builtin": (_unicode("x") + b"(cbuiltins\nexec\n" + _unicode("print('hacked')") + b"o", r"builtins\.exec"),
    # a torch global that is not a tensor rebuild (torch.load runs an unrestricted unpickler)
    "torch_load": (_unicode("x") + b"ctorch\nload\n(" + _unicode("/tmp/evil.pt") + b"tR", r"torch\.load"),
    # a persistent id that is not a storage
    "persistent_id": (_unicode("x") + b"(" + _unicode("module") + _unicode("os") + b"tQ", "unsupported persistent id"),
    # an allowed rebuild function handed something that is not a storage
    "rebuild_non_storage": (_unicode("x") + b"ctorch._utils\n_rebuild_tensor_v2\n(" + _unicode("not a storage")
                            + _int(0) + _int_tuple((2,)) + _int_tuple((1,)) + b"\x89" + _ORDERED_DICT + b"tR",
                            "expects a storage"),
    # a storage key that walks out of data/
    "storage_key_traversal": (_unicode("x") + b"ctorch._utils\n_rebuild_tensor_v2\n((" + _unicode("storage")
                              + b"ctorch\nFloatStorage\n" + _unicode("../../../etc/passwd") + _unicode("cpu")
                              + _int(2) + b"tQ" + _int(0) + _int_tuple((2,)) + _int_tuple((1,)) + b"\x89"
                              + _ORDERED_DICT + b"tR", r"storage 'archive/data/\.\./\.\./\.\./etc/passwd'.*missing"),
}


@pytest.mark.parametrize("name", sorted(MALICIOUS_PICKLES))
def test_pth_reader_refuses_code(tmp_path, name):
    opcodes, message = MALICIOUS_PICKLES[name]
    evil = write_torch_pth(tmp_path / "evil.pth", {"w": np.ones(2, np.float32)}, extra_pickle=opcodes)
    with pytest.raises(TensorFileError, match=r"evil\.pth.*" + message):
        read_torch_state_dict(evil)
    assert not Path("/tmp/evil.pt").exists()


def test_pth_reader_refuses_legacy_and_broken_files(tmp_path):
    legacy = tmp_path / "legacy.pth"
    legacy.write_bytes(pickle.dumps({"w": [1.0, 2.0]}, protocol=2))
    with pytest.raises(TensorFileError, match=r"legacy\.pth.*not a zip-format"):
        read_torch_state_dict(legacy)
    broken = tmp_path / "broken.pth"
    with zipfile.ZipFile(broken, "w") as archive:
        archive.writestr("archive/version", "3\n")
    with pytest.raises(TensorFileError, match="data.pkl"):
        read_torch_state_dict(broken)
    with pytest.raises(TensorFileError, match="no such"):
        torchvision_io.load_torchvision_resnet18(tmp_path / "missing.pth")
    with pytest.raises(TensorFileError, match="suffix"):
        torchvision_io.load_torchvision_resnet18(tmp_path / "weights.npz")


def test_a_stride_zero_view_cannot_ask_for_more_than_its_storage(tmp_path):
    # One float, viewed as 4096 x 4096 with strides (0, 0): a 400-byte file asking for 64 MiB (or, with larger
    # sizes, any amount). A view may not hold more elements than its storage.
    path = one_tensor_pth(tmp_path / "stride0.pth", tensor_pickle("FloatStorage", "0", 1, 0, (4096, 4096), (0, 0)),
                          {"0": np.ones(1, np.float32).tobytes()})
    assert path.stat().st_size < 1000
    with pytest.raises(TensorFileError, match=r"stride0\.pth.*16777216 elements does not fit its storage '0' of 1"):
        read_torch_state_dict(path)


def test_many_overlapping_views_cannot_multiply_a_storage(tmp_path):
    # 100 distinct views, each within a 4000-float storage, overlap to 100 x 15.6 KB from a ~32 KB file.
    storage = np.arange(4000, dtype=np.float32)
    body = b"\x80\x02" + _ORDERED_DICT + b"("
    for index in range(100):
        body += _unicode(f"v{index}") + tensor_pickle("FloatStorage", "0", 4000, index, (3900,), (1,))
    path = write_pth_archive(tmp_path / "views.pth", body + b"u.", {"0": storage.tobytes()})
    with pytest.raises(TensorFileError, match=r"views\.pth: tensor of shape \(3900,\).*max_expansion=16"):
        read_torch_state_dict(path)
    assert len(read_torch_state_dict(path, max_expansion=1000)) == 100  # the limit is the caller's choice


def test_a_zip_entry_larger_than_its_declared_storage_is_not_inflated(tmp_path):
    # data.pkl declares 2 floats; the deflated zip entry holds 64 MiB of zeros in 65 KB.
    zeros = bytes(64 << 20)
    path = one_tensor_pth(tmp_path / "bomb.pth", tensor_pickle("FloatStorage", "0", 2, 0, (2,), (1,)), {"0": zeros},
                          compression=zipfile.ZIP_DEFLATED)
    assert path.stat().st_size < 100_000
    with pytest.raises(TensorFileError, match=r"bomb\.pth: storage 'archive/data/0' is declared as 2 x FloatStorage "
                                              r"\(8 bytes\) in data.pkl but as 67108864 bytes by its zip entry"):
        read_torch_state_dict(path)


def test_a_declared_zip_bomb_is_refused_before_it_is_inflated(tmp_path):
    # data.pkl and the zip entry agree on 16M floats (64 MiB), deflated to 65 KB: past 16 x the file's size.
    numel = 16 << 20
    path = one_tensor_pth(tmp_path / "bomb.pth", tensor_pickle("FloatStorage", "0", numel, 0, (numel,), (1,)),
                          {"0": bytes(4 * numel)}, compression=zipfile.ZIP_DEFLATED)
    with pytest.raises(TensorFileError, match=r"bomb\.pth: storage 'archive/data/0' \(67108864 bytes\) would bring "
                                              r".*max_expansion=16"):
        read_torch_state_dict(path)


def test_a_storage_shorter_than_declared_is_refused(tmp_path):
    path = one_tensor_pth(tmp_path / "short.pth", tensor_pickle("FloatStorage", "0", 4, 0, (4,), (1,)),
                          {"0": np.ones(2, np.float32).tobytes()})
    with pytest.raises(TensorFileError, match=r"short\.pth: storage 'archive/data/0' is declared as 4 x FloatStorage "
                                              r"\(16 bytes\) in data.pkl but as 8 bytes"):
        read_torch_state_dict(path)


def test_nan_weights_are_reported_not_served(tmp_path):
    weights = np.array([1.0, np.nan, 2.0, np.nan], np.float32)
    pth = write_torch_pth(tmp_path / "nan.pth", {"conv.weight": weights, "n": np.array(3, np.int64)})
    with pytest.raises(TensorFileError, match=r"nan\.pth: NaN values in 1 tensor\(s\): conv\.weight \(2 of 4 values\)"):
        read_torch_state_dict(pth)
    np.testing.assert_array_equal(read_torch_state_dict(pth, allow_nan=True)["conv.weight"], weights)
    st = tmp_path / "nan.safetensors"
    write_safetensors(st, {"conv.weight": weights, "bf16": np.array([np.nan], ml_dtypes.bfloat16)})
    with pytest.raises(TensorFileError, match=r"nan\.safetensors: NaN values in 2 tensor\(s\): bf16 \(1 of 1 values\), "
                                              r"conv\.weight \(2 of 4"):
        read_tensor_file(st)
    assert np.isnan(read_safetensors(st, allow_nan=True)["conv.weight"]).sum() == 2
    with pytest.raises(TensorFileError, match=r"nan\.pth: NaN"):
        torchvision_io.load_torchvision_resnet18(pth)


# ---------------------------------------------------------------------------------------------- safetensors


def test_safetensors_round_trip_and_malformed_files(tmp_path):
    tensors = {"b": np.arange(6, dtype=np.int64).reshape(2, 3), "a": np.linspace(0, 1, 5, dtype=np.float32),
               "flag": np.array([True, False, True]), "empty": np.zeros((0, 4), np.float32),
               "scalar": np.array(2.5, np.float64), "strided": np.arange(12, dtype=np.int16).reshape(3, 4)[:, ::2]}
    path = tmp_path / "t.safetensors"
    write_safetensors(path, tensors, metadata={"format": "pt"})
    raw = path.read_bytes()
    (header_len,) = struct.unpack("<Q", raw[:8])
    assert header_len % 8 == 0 and raw[8:9] == b"{"
    assert raw == safetensors_save({k: np.asarray(v, order="C") for k, v in tensors.items()}, {"format": "pt"})
    assert read_safetensors_metadata(path) == {"format": "pt"}
    back = read_safetensors(path)
    assert set(back) == set(tensors)
    for key in tensors:
        assert back[key].dtype == tensors[key].dtype and back[key].shape == tensors[key].shape, key
        np.testing.assert_array_equal(back[key], tensors[key])
    write_safetensors(path, {"w": np.ones(2, np.float32)})
    assert read_safetensors_metadata(path) == {} and b"__metadata__" not in path.read_bytes()

    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(struct.pack("<Q", 1000) + b"{}")
    with pytest.raises(TensorFileError, match=r"bad\.safetensors: not a valid safetensors file .*header length"):
        read_safetensors(bad)
    short = tmp_path / "short.safetensors"
    header = b'{"w":{"dtype":"F32","shape":[4],"data_offsets":[0,16]}}'
    short.write_bytes(struct.pack("<Q", len(header)) + header + b"\0" * 8)
    with pytest.raises(TensorFileError, match=r"short\.safetensors: not a valid safetensors file .*not fully covered"):
        read_safetensors(short)
    complex_file = tmp_path / "complex.safetensors"
    header = b'{"z":{"dtype":"C64","shape":[1],"data_offsets":[0,8]}}'
    complex_file.write_bytes(struct.pack("<Q", len(header)) + header + b"\0" * 8)
    with pytest.raises(TensorFileError, match=r"complex\.safetensors: tensor 'z' has unsupported dtype 'C64'"):
        read_safetensors(complex_file)
    with pytest.raises(TensorFileError, match=r"cannot write tensor 'z' of dtype complex64"):
        write_safetensors(tmp_path / "c.safetensors", {"z": np.zeros(1, np.complex64)})
    with pytest.raises(TensorFileError, match="no such safetensors file"):
        read_safetensors(tmp_path / "missing.safetensors")


def test_bfloat16_is_read_as_float32_exactly_and_written_as_bf16(tmp_path):
    values = np.array([1.5, -2.0, 3.140625, 1e-38, -np.inf], ml_dtypes.bfloat16)
    path = tmp_path / "bf16.safetensors"
    write_safetensors(path, {"w": values})
    assert b'"dtype":"BF16"' in path.read_bytes()
    back = read_safetensors(path)["w"]
    assert back.dtype == np.float32
    np.testing.assert_array_equal(back, values.astype(np.float32))
    # the bit patterns: bfloat16 is the top half of float32
    np.testing.assert_array_equal(back.view(np.uint32) >> 16, values.view(np.uint16))


def test_written_files_are_byte_identical_to_lerobots(tmp_path):
    paths = sorted(LEROBOT06.glob("*.safetensors"))  # written by lerobot 0.6.1 (safetensors.torch)
    assert len(paths) == 3
    for path in paths:
        write_safetensors(tmp_path / path.name, read_safetensors(path))
        assert (tmp_path / path.name).read_bytes() == path.read_bytes(), path.name


def test_save_lerobot_writes_lerobots_bytes(tmp_path):
    from jaxact.models import lerobot_io

    out = lerobot_io.save_lerobot(lerobot_io.load_lerobot(LEROBOT06), tmp_path / "pretrained_model")
    for name in (lerobot_io.WEIGHTS_FILE, lerobot_io.NORMALIZER_STATE_FILE):
        assert (out / name).read_bytes() == (LEROBOT06 / name).read_bytes(), name
