"""The kernels jaxact's models run, and which ones, as config.

- :mod:`.attention`: memory-light training attention (hashed dropout mask, recomputing backward pass), its fused
  Pallas form, cuDNN's fused attention and the plain reference; ``hashed_dropout``.
- :mod:`.pooling`: the ResNet stem's max-pool with a gather backward, and ReLU + max-pool fused.
- :mod:`.conv`: a stride-2 conv as a stride-1 conv over a space-to-depth view (the ResNet stem).
- :mod:`.config`: ``KernelConfig`` (a field of every model config) and ``resolve`` (``"auto"`` -> a concrete
  kernel, once, outside ``jit``, from the devices, the mesh and the compute dtype).
"""

from jaxact.models.kernels.config import (
    KernelConfig,
    KernelConfigError,
    attention_kernel,
    dropout_attention_kernel,
    resolve,
)

__all__ = ["KernelConfig", "KernelConfigError", "resolve", "attention_kernel", "dropout_attention_kernel"]
