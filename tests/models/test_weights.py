"""The pretrained-weights cache: one checked download per URL (served here from file:// URLs), atomic, and clear
errors for a wrong hash, a bad name or a missing file."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from jaxact.models import weights
from jaxact.models.weights import WeightsError, WeightsFile, download_weights, resolve_backbone_weights

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "torch_pth" / "state_dict.pth"


def _served(tmp_path: Path, payload: bytes, *, name_hash_digits: int | None = 8, stem: str = "resnet18") -> str:
    """A file:// URL of ``payload``, named torchvision-style with the first digits of its SHA-256."""
    digest = hashlib.sha256(payload).hexdigest()
    name = f"{stem}-{digest[:name_hash_digits]}.pth" if name_hash_digits else f"{stem}.pth"
    served = tmp_path / "server" / name
    served.parent.mkdir(parents=True, exist_ok=True)
    served.write_bytes(payload)
    return served.as_uri()


def _cache_files(cache: Path) -> list[str]:
    return sorted(p.name for p in cache.iterdir()) if cache.exists() else []


def test_a_url_is_downloaded_once_into_the_cache_and_checked_by_the_hash_in_its_name(tmp_path):
    payload = FIXTURE.read_bytes()  # a real torch.save file, so the cached copy loads like the original
    url = _served(tmp_path, payload)
    cache = tmp_path / "cache"
    path = resolve_backbone_weights(url, cache_dir=cache)
    assert path.parent == cache and path.name == url.rsplit("/", 1)[1] and path.read_bytes() == payload
    assert _cache_files(cache) == [path.name]  # no temporary file left behind
    from jaxact.models.tensor_files import read_tensor_file

    np.testing.assert_array_equal(read_tensor_file(path)["conv.weight"], read_tensor_file(FIXTURE)["conv.weight"])
    # The second resolve is served from the cache: the server may be gone.
    Path(url.removeprefix("file://")).unlink()
    assert resolve_backbone_weights(url, cache_dir=cache) == path


def test_the_cache_folder_comes_from_JAXACT_CACHE(tmp_path, monkeypatch):
    url = _served(tmp_path, b"weights bytes")
    monkeypatch.setenv(weights.CACHE_ENV, str(tmp_path / "env_cache"))
    path = resolve_backbone_weights(url)
    assert path.parent == tmp_path / "env_cache"
    monkeypatch.delenv(weights.CACHE_ENV)
    assert weights.weights_cache_dir() == Path.home() / ".cache" / "jaxact" / "weights"


def test_a_full_sha256_is_checked_when_known(tmp_path):
    payload = b"full hash checked"
    url = _served(tmp_path, payload, name_hash_digits=None)
    good = hashlib.sha256(payload).hexdigest()
    assert download_weights(url, sha256=good.upper(), cache_dir=tmp_path / "c").read_bytes() == payload
    bad = "0" * 64
    with pytest.raises(WeightsError) as err:
        download_weights(url, sha256=bad, cache_dir=tmp_path / "c2")
    assert url in str(err.value) and bad in str(err.value) and good in str(err.value)
    assert _cache_files(tmp_path / "c2") == []


def test_a_hash_mismatch_deletes_the_temporary_file_names_url_expected_and_actual_and_caches_nothing(tmp_path):
    url = _served(tmp_path, b"the published bytes")
    served = Path(url.removeprefix("file://"))
    served.write_bytes(b"tampered bytes")  # the name's prefix no longer matches the content
    expected = served.name.split("-")[1].split(".")[0]
    actual = hashlib.sha256(b"tampered bytes").hexdigest()
    cache = tmp_path / "cache"
    with pytest.raises(WeightsError) as err:
        resolve_backbone_weights(url, cache_dir=cache)
    message = str(err.value)
    assert url in message and f"expected {expected}" in message and actual in message
    assert _cache_files(cache) == []


def test_a_corrupted_cached_file_is_refused_not_used(tmp_path):
    url = _served(tmp_path, b"good bytes")
    cache = tmp_path / "cache"
    path = resolve_backbone_weights(url, cache_dir=cache)
    path.write_bytes(b"bit rot")
    with pytest.raises(WeightsError, match="cached copy.*delete it"):
        resolve_backbone_weights(url, cache_dir=cache)
    assert path.read_bytes() == b"bit rot"  # left for the user to look at


def test_imagenet_names_torchvisions_resnet18_file_and_its_full_hash(tmp_path, monkeypatch):
    known = weights.NAMED_WEIGHTS["imagenet"]
    assert known.url == "https://download.pytorch.org/models/resnet18-f37072fd.pth"
    assert known.sha256.startswith(weights.hash_prefix_from_name(known.filename)) and len(known.sha256) == 64
    payload = b"stand-in for the ImageNet file"
    url = _served(tmp_path, payload, name_hash_digits=None)
    monkeypatch.setitem(weights.NAMED_WEIGHTS, "imagenet",
                        WeightsFile(url=url, sha256=hashlib.sha256(payload).hexdigest()))
    assert resolve_backbone_weights("ImageNet", cache_dir=tmp_path / "c").read_bytes() == payload


def test_an_unreachable_url_says_where_to_put_the_file(tmp_path):
    url = (tmp_path / "nowhere" / "resnet18-f37072fd.pth").as_uri()
    cache = tmp_path / "cache"
    with pytest.raises(WeightsError) as err:
        resolve_backbone_weights(url, cache_dir=cache)
    assert url in str(err.value) and str(cache / "resnet18-f37072fd.pth") in str(err.value)
    assert _cache_files(cache) == []


def test_random_init_local_files_and_bad_specs(tmp_path):
    for spec in (None, "none", "Random"):
        assert resolve_backbone_weights(spec) is None
    assert resolve_backbone_weights(FIXTURE) == FIXTURE  # a local file is used where it is
    with pytest.raises(WeightsError, match="no such weights file"):
        resolve_backbone_weights(tmp_path / "missing.pth")
    with pytest.raises(WeightsError, match="unsupported URL scheme 'ftp'"):
        resolve_backbone_weights("ftp://host/resnet18-f37072fd.pth")
    with pytest.raises(WeightsError, match="no hash to check"):
        download_weights(_served(tmp_path, b"x", name_hash_digits=None), cache_dir=tmp_path / "c")
    with pytest.raises(WeightsError, match="64 hex digits"):
        download_weights(_served(tmp_path, b"x"), sha256="abc", cache_dir=tmp_path / "c")
    with pytest.raises(WeightsError, match="names no file"):
        download_weights("file:///", sha256="0" * 64, cache_dir=tmp_path / "c")
    assert weights.hash_prefix_from_name("resnet18-f37072fd.pth") == "f37072fd"
    assert weights.hash_prefix_from_name("my-model-v2.pth") is None


def test_jaxact_train_resolves_backbone_weights_before_training(tmp_path, capsys):
    from jaxact.cli import main

    dataset = Path(__file__).resolve().parents[1] / "fixtures" / "datasets" / "lerobot06_v30_h264"
    missing = (tmp_path / "offline" / "resnet18-f37072fd.pth").as_uri()
    assert main(["train", str(dataset), str(tmp_path / "run"), "--backbone-weights", missing]) == 1
    err = capsys.readouterr().err
    assert "jaxact train: error:" in err and missing in err and "download failed" in err
    assert not (tmp_path / "run").exists()  # nothing was trained
