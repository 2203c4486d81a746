"""torchvision ResNet-18 weights <-> jaxact's ResNet-18 variables (:mod:`jaxact.models.resnet`).

Interop sits above the models: the models take loaded variables (``act.init(..., backbone=variables)``), never a
file. Nothing is downloaded: pass the file that ``ResNet18_Weights.IMAGENET1K_V1`` names (``resnet18-f37072fd.pth``)
or its safetensors conversion::

    backbone = load_torchvision_resnet18("resnet18-f37072fd.pth")    # {"params": conv kernels, "constants": BN}
    tensors = flax_to_torchvision(backbone)                           # {"layer1.0.conv1.weight": (O, I, kh, kw)}
"""

from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np

from jaxact.models.resnet import BN_BUFFERS, CONSTANTS, RESNET18_STAGES, init_resnet18
from jaxact.models.tensor_files import read_tensor_file

__all__ = ["torchvision_to_flax", "flax_to_torchvision", "load_torchvision_resnet18"]


# ---------------------------------------------------------------------------------- torchvision names <-> Flax


def _module_paths() -> list[tuple[str, tuple[str, ...], str]]:
    """(torch module name, Flax path, kind) for every conv ("conv") and frozen BN ("bn") of ResNet-18."""
    paths = [("conv1", ("conv1",), "conv"), ("bn1", ("bn1",), "bn")]
    for stage, _, stride in RESNET18_STAGES:
        for index in range(2):
            block = f"{stage}_{index}"
            for name in ("conv1", "bn1", "conv2", "bn2"):
                paths.append((f"{stage}.{index}.{name}", (block, name), "conv" if name.startswith("conv") else "bn"))
            if index == 0 and stage != "layer1":
                paths.append((f"{stage}.{index}.downsample.0", (block, "downsample_conv"), "conv"))
                paths.append((f"{stage}.{index}.downsample.1", (block, "downsample_bn"), "bn"))
    return paths


def _set(tree: dict, path: tuple[str, ...], value: Any) -> None:
    for key in path[:-1]:
        tree = tree.setdefault(key, {})
    tree[path[-1]] = value


def _get(tree: dict, path: tuple[str, ...]) -> Any:
    for key in path:
        tree = tree[key]
    return tree


def torchvision_to_flax(state_dict: dict[str, np.ndarray], prefix: str = "", source: str = "state dict") -> dict:
    """torchvision ResNet-18 tensors (``{prefix + "layer1.0.conv1.weight": (O, I, kh, kw), ...}``) -> variables.

    ``fc.*`` and ``num_batches_tracked`` are ignored; any other missing, extra or misshapen tensor raises a
    ``ValueError`` naming ``source`` and the key.
    """
    expected_shapes = jax.eval_shape(init_resnet18, jax.random.key(0))
    params: dict = {}
    constants: dict = {}
    used = set()
    missing = []
    for torch_name, flax_path, kind in _module_paths():
        names = ("weight",) if kind == "conv" else BN_BUFFERS
        for buffer in names:
            key = f"{prefix}{torch_name}.{buffer}"
            if key not in state_dict:
                missing.append(key)
                continue
            used.add(key)
            value = np.asarray(state_dict[key], dtype=np.float32)
            if kind == "conv":
                value = value.transpose(2, 3, 1, 0) if value.ndim == 4 else value
                target = ("params", *flax_path, "kernel")
                _set(params, (*flax_path, "kernel"), value)
            else:
                target = (CONSTANTS, *flax_path, buffer)
                _set(constants, (*flax_path, buffer), value)
            want = _get(expected_shapes, target).shape
            if value.shape != want:
                raise ValueError(f"{source}: {key} has shape {tuple(state_dict[key].shape)}, expected the torch "
                                 f"layout of Flax shape {want}")
    if missing:
        raise ValueError(f"{source}: missing ResNet-18 tensors {missing[:6]}{' ...' if len(missing) > 6 else ''} "
                         f"({len(missing)} missing; key prefix {prefix!r})")
    extra = [
        k for k in state_dict
        if k.startswith(prefix) and k not in used and not k.endswith("num_batches_tracked")
        and not k[len(prefix):].startswith("fc.")
    ]
    if extra:
        raise ValueError(f"{source}: unexpected ResNet-18 tensors {extra[:6]} (key prefix {prefix!r})")
    return {"params": params, CONSTANTS: constants}


def flax_to_torchvision(variables: dict, prefix: str = "") -> dict[str, np.ndarray]:
    """The inverse of :func:`torchvision_to_flax`: variables -> ``{prefix + torch name: float32 array}``."""
    out: dict[str, np.ndarray] = {}
    for torch_name, flax_path, kind in _module_paths():
        if kind == "conv":
            kernel = np.asarray(_get(variables["params"], (*flax_path, "kernel")), dtype=np.float32)
            out[f"{prefix}{torch_name}.weight"] = np.ascontiguousarray(kernel.transpose(3, 2, 0, 1))
        else:
            for buffer in BN_BUFFERS:
                value = _get(variables[CONSTANTS], (*flax_path, buffer))
                out[f"{prefix}{torch_name}.{buffer}"] = np.asarray(value, dtype=np.float32)
    return out


def load_torchvision_resnet18(path: str | os.PathLike, prefix: str = "") -> dict:
    """Variables ``{"params", "constants"}`` from a local torchvision ResNet-18 ``.pth`` or ``.safetensors`` file.

    Nothing is downloaded: pass the file that ``ResNet18_Weights.IMAGENET1K_V1`` names
    (``resnet18-f37072fd.pth``) or its safetensors conversion.
    """
    return torchvision_to_flax(read_tensor_file(path), prefix=prefix, source=str(path))
