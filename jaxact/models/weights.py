"""Pretrained backbone weights: one download into a cache, checked against its SHA-256, then a local file.

```python
path = resolve_backbone_weights("imagenet")          # torchvision's ResNet-18 (IMAGENET1K_V1), downloaded once
path = resolve_backbone_weights("https://host/resnet18-f37072fd.pth")   # any URL (file:// too)
path = resolve_backbone_weights("weights/resnet18.safetensors")         # a local file, used as it is
resolve_backbone_weights(None) is None                                   # also "none" / "random": random init
train_policy(..., backbone_weights=path)             # jaxact.models.torchvision_io.load_torchvision_resnet18 reads it
```

Cache: ``$JAXACT_CACHE`` if set, else ``~/.cache/jaxact/weights``; a file keeps its URL's name. A download is
streamed to a temporary file in the cache folder while it is hashed, and renamed into place only when the hash
matches, so the cache never holds a partial or wrong file (a mismatch deletes the temporary file and raises
``WeightsError`` naming the URL, the expected and the actual hash). The hash checked: the full SHA-256 when it
is known (``imagenet``, or ``sha256=``), else the hex digits between a ``-`` and a ``.`` of the file name, as torchvision
names its files (``resnet18-f37072fd.pth``: the first 8 hex digits of its SHA-256) and as ``torch.hub`` checks
them. A file already in the cache is checked the same way before it is used. Standard library only.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import re
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

from jaxact import files

__all__ = ["WeightsError", "WeightsFile", "IMAGENET_RESNET18", "NAMED_WEIGHTS", "CACHE_ENV", "weights_cache_dir",
           "hash_prefix_from_name", "sha256_of", "download_weights", "resolve_backbone_weights"]

CACHE_ENV = "JAXACT_CACHE"
RANDOM_INIT = ("none", "random")  # spellings of "no pretrained weights"
_CHUNK_BYTES = 1 << 20
# torch.hub's rule: the first run of hex digits between a "-" and a "." in the file name.
_NAME_HASH = re.compile(r"-([a-f0-9]+)\.")


class WeightsError(ValueError):
    """A weights file that cannot be had or does not match its hash; the message names the URL or file."""


@dataclasses.dataclass(frozen=True)
class WeightsFile:
    """A published weights file: where it is and its SHA-256 (64 hex digits; None: only the name's prefix)."""

    url: str
    sha256: str | None = None

    @property
    def filename(self) -> str:
        return _url_filename(self.url)


# torchvision's ResNet18_Weights.IMAGENET1K_V1, the backbone LeRobot's ACT and the study start from.
IMAGENET_RESNET18 = WeightsFile(
    url="https://download.pytorch.org/models/resnet18-f37072fd.pth",
    sha256="f37072fd47e89c5e827621c5baffa7500819f7896bbacec160b1a16c560e07ec",  # 46,830,571 bytes
)
NAMED_WEIGHTS = {"imagenet": IMAGENET_RESNET18}


def weights_cache_dir(cache_dir: str | os.PathLike | None = None) -> Path:
    """``cache_dir``, else ``$JAXACT_CACHE``, else ``~/.cache/jaxact/weights`` (not created here)."""
    if cache_dir is not None:
        return Path(cache_dir)
    env = os.environ.get(CACHE_ENV)
    return Path(env) if env else Path.home() / ".cache" / "jaxact" / "weights"


def hash_prefix_from_name(name: str) -> str | None:
    """The SHA-256 prefix a torchvision-style file name carries (``resnet18-f37072fd.pth`` -> ``f37072fd``)."""
    match = _NAME_HASH.search(name)
    return match.group(1) if match else None


def sha256_of(path: str | os.PathLike) -> str:
    """The SHA-256 of a file, hex."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(_CHUNK_BYTES), b""):
            digest.update(block)
    return digest.hexdigest()


def _url_filename(url: str) -> str:
    name = Path(urllib.parse.unquote(urllib.parse.urlparse(url).path)).name
    if not name or name in (".", ".."):
        raise WeightsError(f"{url}: the URL names no file (expected a path ending in a file name such as "
                           f"resnet18-f37072fd.pth)")
    return name


def _expected_hash(url: str, sha256: str | None) -> str:
    if sha256 is not None:
        sha256 = sha256.lower()
        if not re.fullmatch(r"[0-9a-f]{64}", sha256):
            raise WeightsError(f"{url}: sha256 must be 64 hex digits, got {sha256!r}")
        return sha256
    prefix = hash_prefix_from_name(_url_filename(url))
    if prefix is None:
        raise WeightsError(f"{url}: no hash to check the download against: give its sha256, or a file name that "
                           f"carries its SHA-256 prefix after a '-' as torchvision's do (resnet18-f37072fd.pth)")
    return prefix


def _check(actual: str, expected: str) -> bool:
    return actual[:len(expected)] == expected


def download_weights(url: str, *, sha256: str | None = None, cache_dir: str | os.PathLike | None = None,
                     progress: bool = False) -> Path:
    """The cached copy of ``url`` (http, https or file), downloaded once and checked against its hash.

    sha256: the full SHA-256 (hex) to check; None checks the SHA-256 prefix in the file name (torchvision's
    convention), and a name without one is refused. Returns the file's path in the cache.
    """
    expected = _expected_hash(url, sha256)
    directory = weights_cache_dir(cache_dir)
    target = directory / _url_filename(url)
    if target.is_file():
        actual = sha256_of(target)
        if not _check(actual, expected):
            raise WeightsError(f"{target}: the cached copy of {url} has SHA-256 {actual}, expected {expected}; "
                               f"delete it to download it again")
        return target
    received = 0

    def download(tmp: Path) -> None:  # streamed into a temporary file in the cache while it is hashed
        nonlocal received
        digest = hashlib.sha256()
        with open(tmp, "wb") as out:
            try:
                with urllib.request.urlopen(url, timeout=60) as response:  # noqa: S310 (http/https/file by design)
                    total = response.headers.get("Content-Length")
                    while block := response.read(_CHUNK_BYTES):
                        out.write(block)
                        digest.update(block)
                        received += len(block)
                        if progress and total:
                            print(f"\rdownload {target.name}: {received / 1e6:.1f} / {int(total) / 1e6:.1f} MB",
                                  end="", flush=True)
            except (urllib.error.URLError, OSError, ValueError) as err:
                raise WeightsError(f"{url}: download failed ({err}); without network, put the file at {target} "
                                   f"or pass its local path") from err
        if progress and received:
            print(flush=True)
        actual = digest.hexdigest()
        if not _check(actual, expected):
            raise WeightsError(f"{url}: downloaded {received} bytes with SHA-256 {actual}, expected {expected}; "
                               f"nothing was cached")

    files.replace(files.write_new(target, download), target)  # renamed into place only when the hash matches
    return target


def resolve_backbone_weights(spec: str | os.PathLike | None, *, cache_dir: str | os.PathLike | None = None,
                             progress: bool = False) -> Path | None:
    """A local weights file for ``spec``: None / "none" / "random" -> None (random init); a name in
    ``NAMED_WEIGHTS`` ("imagenet") or a URL -> its checked, cached download; anything else -> an existing local
    file (``.pth`` or ``.safetensors``), used as it is."""
    if spec is None:
        return None
    text = os.fspath(spec)
    if text.lower() in RANDOM_INIT:
        return None
    if text.lower() in NAMED_WEIGHTS:
        known = NAMED_WEIGHTS[text.lower()]
        return download_weights(known.url, sha256=known.sha256, cache_dir=cache_dir, progress=progress)
    if re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*://", text):
        scheme = urllib.parse.urlparse(text).scheme.lower()
        if scheme not in ("http", "https", "file"):
            raise WeightsError(f"{text}: unsupported URL scheme {scheme!r}; expected http, https or file")
        return download_weights(text, cache_dir=cache_dir, progress=progress)
    path = Path(text).expanduser()
    if not path.is_file():
        raise WeightsError(f"{path}: no such weights file; expected a torchvision ResNet-18 .pth / .safetensors "
                           f"file, a URL, one of {sorted(NAMED_WEIGHTS)} or one of {list(RANDOM_INIT)}")
    return path
