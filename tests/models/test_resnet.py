"""ResNet-18 (NHWC, frozen BN) against a float64 numpy reference, and torch-free torchvision weight loading."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxact.models import resnet, torchvision_io
from jaxact.models.kernels import KernelConfig
from jaxact.models.kernels.conv import stride2_conv_as_space_to_depth
from jaxact.models.kernels.pooling import max_pool_3x3_s2, relu_max_pool_3x3_s2
from jaxact.models.tensor_files import write_safetensors
from test_tensor_files import write_torch_pth  # torch.save's zip format, written without torch


def _torchvision_state_dict(seed=0):
    """A random state dict with every tensor torchvision's resnet18 has, in its layouts (incl. fc, counters)."""
    rng = np.random.default_rng(seed)
    variables = jax.eval_shape(resnet.init_resnet18, jax.random.key(0))
    template = torchvision_io.flax_to_torchvision(
        jax.tree.map(lambda s: np.zeros(s.shape, np.float32), variables)
    )
    state_dict = {}
    for name, value in template.items():
        if name.endswith("running_var"):
            state_dict[name] = rng.uniform(0.5, 2.0, value.shape).astype(np.float32)
        elif name.endswith("weight") and value.ndim == 4:
            fan_in = np.prod(value.shape[1:])
            state_dict[name] = (rng.standard_normal(value.shape) * np.sqrt(2.0 / fan_in)).astype(np.float32)
        else:
            state_dict[name] = (rng.standard_normal(value.shape) * 0.1 + (name.endswith(".weight"))).astype(np.float32)
        if name.endswith("running_var"):
            state_dict[name.replace("running_var", "num_batches_tracked")] = np.array(7, np.int64)
    state_dict["fc.weight"] = rng.standard_normal((1000, 512)).astype(np.float32)
    state_dict["fc.bias"] = np.zeros(1000, np.float32)
    return state_dict


# ------------------------------------------------------------------------------- numpy float64 reference


def _np_conv(x, weight_oihw, stride, pad):
    x = np.pad(x, ((0, 0), (pad, pad), (pad, pad), (0, 0)))
    kh, kw = weight_oihw.shape[2:]
    windows = np.lib.stride_tricks.sliding_window_view(x, (kh, kw), axis=(1, 2))[:, ::stride, ::stride]
    return np.einsum("nhwcij,ocij->nhwo", windows, weight_oihw.astype(np.float64))


def _np_bn(x, sd, name):
    scale = sd[f"{name}.weight"] / np.sqrt(sd[f"{name}.running_var"].astype(np.float64) + 1e-5)
    return x * scale + (sd[f"{name}.bias"] - sd[f"{name}.running_mean"] * scale)


def _np_maxpool(x):
    x = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), constant_values=-np.inf)
    return np.lib.stride_tricks.sliding_window_view(x, (3, 3), axis=(1, 2))[:, ::2, ::2].max(axis=(-1, -2))


def _np_resnet18(x, sd):
    relu = lambda v: np.maximum(v, 0.0)
    x = relu(_np_bn(_np_conv(x.astype(np.float64), sd["conv1.weight"], 2, 3), sd, "bn1"))
    x = _np_maxpool(x)
    for stage, _, stride in resnet.RESNET18_STAGES:
        for index in range(2):
            p = f"{stage}.{index}"
            s = stride if index == 0 else 1
            y = relu(_np_bn(_np_conv(x, sd[f"{p}.conv1.weight"], s, 1), sd, f"{p}.bn1"))
            y = _np_bn(_np_conv(y, sd[f"{p}.conv2.weight"], 1, 1), sd, f"{p}.bn2")
            if f"{p}.downsample.0.weight" in sd:
                x = _np_bn(_np_conv(x, sd[f"{p}.downsample.0.weight"], s, 0), sd, f"{p}.downsample.1")
            x = relu(x + y)
    return x


# ----------------------------------------------------------------------------------------------- tests


def test_parameter_count_and_feature_shapes():
    shapes = jax.eval_shape(lambda key: resnet.init_resnet18(key, (480, 640)), jax.random.key(0))
    assert sum(int(np.prod(s.shape)) for s in jax.tree.leaves(shapes["params"])) == 11_166_912
    assert sum(int(np.prod(s.shape)) for s in jax.tree.leaves(shapes[resnet.CONSTANTS])) == 4 * 4_800
    out = jax.eval_shape(lambda v, x: resnet.ResNet18().apply(v, x), shapes, jnp.zeros((2, 480, 640, 3)))
    assert out.shape == (2, 15, 20, 512)
    assert resnet.feature_map_size(480, 640) == (15, 20)
    assert resnet.feature_map_size(96, 96) == (3, 3)
    assert resnet.feature_map_size(50, 70) == out_shape_of(50, 70)


def out_shape_of(h, w):
    shapes = jax.eval_shape(resnet.init_resnet18, jax.random.key(0))
    return jax.eval_shape(lambda v, x: resnet.ResNet18().apply(v, x), shapes, jnp.zeros((1, h, w, 3))).shape[1:3]


def test_forward_matches_float64_reference_with_odd_sizes():
    state_dict = _torchvision_state_dict()
    variables = torchvision_io.torchvision_to_flax(state_dict)
    images = np.random.default_rng(1).standard_normal((2, 37, 50, 3)).astype(np.float32)
    with jax.default_matmul_precision("highest"):
        got = np.asarray(jax.jit(resnet.ResNet18().apply)(variables, images))
    want = _np_resnet18(images, state_dict)
    assert got.shape == want.shape == (2, 2, 2, 512)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4 * np.abs(want).max())


def test_bfloat16_compute_keeps_float32_params_and_stays_close():
    variables = torchvision_io.torchvision_to_flax(_torchvision_state_dict())
    images = np.random.default_rng(2).standard_normal((1, 40, 40, 3)).astype(np.float32)
    full = jax.jit(resnet.ResNet18().apply)(variables, images)
    half = jax.jit(resnet.ResNet18(dtype=jnp.bfloat16).apply)(variables, images)
    assert half.dtype == jnp.bfloat16
    init = jax.eval_shape(resnet.ResNet18(dtype=jnp.bfloat16).init, jax.random.key(0), images)
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(init))
    rel = np.linalg.norm(np.asarray(half, np.float32) - full) / np.linalg.norm(full)
    assert rel < 0.05


def test_frozen_bn_stats_are_constants_not_params():
    variables = jax.eval_shape(resnet.init_resnet18, jax.random.key(0))
    assert set(variables) == {"params", resnet.CONSTANTS}
    assert set(variables[resnet.CONSTANTS]["bn1"]) == {"weight", "bias", "running_mean", "running_var"}
    assert "bn1" not in variables["params"]
    assert set(variables[resnet.CONSTANTS]["layer2_0"]) == {"bn1", "bn2", "downsample_bn"}
    # FrozenBatchNorm: y = x * w / sqrt(var + 1e-5) + (b - mean * w / sqrt(var + 1e-5)), stats from "constants".
    bn = resnet.FrozenBatchNorm()
    stats = {"weight": jnp.array([2.0, 0.5]), "bias": jnp.array([1.0, -1.0]),
             "running_mean": jnp.array([3.0, -2.0]), "running_var": jnp.array([4.0, 0.25])}
    x = jnp.array([[[[1.0, 2.0]]]])
    y = bn.apply({resnet.CONSTANTS: stats}, x)
    scale = np.array([2.0, 0.5]) / np.sqrt(np.array([4.0, 0.25]) + 1e-5)
    np.testing.assert_allclose(y[0, 0, 0], np.array([1.0, 2.0]) * scale + np.array([1.0, -1.0])
                               - np.array([3.0, -2.0]) * scale, rtol=1e-6)
    assert set(bn.init(jax.random.key(0), x)) == {resnet.CONSTANTS}  # no trainable parameters at all


def test_folded_conv_bn_equals_conv_then_frozen_bn_and_keeps_the_layout():
    import flax.linen as nn

    class Folded(nn.Module):
        @nn.compact
        def __call__(self, x):
            return resnet.conv_frozen_bn(x, 5, 3, 2, 1, "conv", "bn")

    x = jax.random.normal(jax.random.key(0), (2, 9, 7, 4))
    variables = Folded().init(jax.random.key(1), x)
    assert variables["params"]["conv"]["kernel"].shape == (3, 3, 4, 5)
    assert set(variables[resnet.CONSTANTS]["bn"]) == {"weight", "bias", "running_mean", "running_var"}
    rng = np.random.default_rng(2)
    stats = {"weight": rng.normal(1, 0.5, 5), "bias": rng.normal(0, 1, 5), "running_mean": rng.normal(0, 1, 5),
             "running_var": rng.uniform(0.2, 3, 5)}
    stats = {k: jnp.asarray(v, jnp.float32) for k, v in stats.items()}
    kernel = variables["params"]["conv"]["kernel"]
    got, grad = jax.value_and_grad(
        lambda k: jnp.sum(jnp.sin(Folded().apply({"params": {"conv": {"kernel": k}}, resnet.CONSTANTS: {"bn": stats}}, x))))(kernel)

    def unfolded(k):
        y = jax.lax.conv_general_dilated(x, k, (2, 2), ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                         precision="highest")
        return jnp.sum(jnp.sin(resnet.FrozenBatchNorm().apply({resnet.CONSTANTS: stats}, y)))

    want, want_grad = jax.value_and_grad(unfolded)(kernel)
    np.testing.assert_allclose(got, want, rtol=1e-4)
    np.testing.assert_allclose(grad, want_grad, rtol=1e-4, atol=1e-4 * float(jnp.abs(want_grad).max()))


@pytest.mark.parametrize("height, width", [(48, 64), (47, 63), (30, 41)])
def test_stride2_conv_as_space_to_depth_equals_the_direct_conv(height, width):
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(size=(2, height, width, 3)), jnp.float32)
    kernel = jnp.asarray(rng.normal(size=(7, 7, 3, 8)), jnp.float32)
    direct = jax.lax.conv_general_dilated(x, kernel, (2, 2), ((3, 3), (3, 3)),
                                          dimension_numbers=("NHWC", "HWIO", "NHWC"))
    np.testing.assert_allclose(stride2_conv_as_space_to_depth(x, kernel, 3), direct, atol=5e-5)
    grads = [jax.grad(lambda k, f=f: jnp.sum(jnp.tanh(f(k))))(kernel) for f in (
        lambda k: stride2_conv_as_space_to_depth(x, k, 3),
        lambda k: jax.lax.conv_general_dilated(x, k, (2, 2), ((3, 3), (3, 3)),
                                               dimension_numbers=("NHWC", "HWIO", "NHWC")))]
    np.testing.assert_allclose(grads[0], grads[1], rtol=1e-4, atol=1e-4)


def test_resnet_with_the_space_to_depth_stem_keeps_its_output():
    model = resnet.ResNet18()  # KernelConfig().stem_conv == "space_to_depth"
    images = jnp.asarray(np.random.default_rng(2).random((2, 48, 64, 3)), jnp.float32)
    variables = model.init(jax.random.key(0), images)
    direct = resnet.ResNet18(kernels=KernelConfig(stem_conv="direct")).apply(variables, images)
    np.testing.assert_allclose(model.apply(variables, images), direct, rtol=1e-4, atol=1e-5)


def test_max_pool_backward_gives_each_window_gradient_to_its_first_maximum():
    import flax.linen as nn

    # Integer-valued input: many ties inside windows; odd and even sizes.
    for shape in ((2, 9, 11, 3), (1, 10, 8, 2)):
        x = jnp.round(2 * jax.random.normal(jax.random.key(shape[1]), shape))
        reference = lambda z: nn.max_pool(z, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))  # noqa: E731
        y = max_pool_3x3_s2(x)
        np.testing.assert_array_equal(y, reference(x))
        weights = jax.random.normal(jax.random.key(7), y.shape)
        grad = jax.grad(lambda z: jnp.sum(max_pool_3x3_s2(z) * weights))(x)
        want = jax.grad(lambda z: jnp.sum(reference(z) * weights))(x)
        np.testing.assert_allclose(grad, want, atol=1e-6)
    # One window, all equal: the whole gradient goes to its first (top-left) element.
    grad = jax.grad(lambda z: max_pool_3x3_s2(z)[0, 0, 0, 0])(jnp.ones((1, 2, 2, 1)))
    np.testing.assert_array_equal(grad[0, :, :, 0], [[1.0, 0.0], [0.0, 0.0]])


def test_fused_relu_max_pool_equals_relu_then_max_pool_in_values_and_gradients():
    # Integer-valued input around 0: ties, windows whose max is 0 or negative; odd and even sizes; bf16 too.
    for shape, dtype in (((2, 9, 11, 3), jnp.float32), ((1, 10, 8, 2), jnp.float32), ((2, 7, 6, 4), jnp.bfloat16)):
        x = jnp.round(1.5 * jax.random.normal(jax.random.key(shape[1]), shape) - 0.5).astype(dtype)
        separate = lambda z: max_pool_3x3_s2(jax.nn.relu(z))  # noqa: E731
        y = relu_max_pool_3x3_s2(x)
        assert y.dtype == dtype
        np.testing.assert_array_equal(np.asarray(y, np.float32), np.asarray(separate(x), np.float32))
        weights = jax.random.normal(jax.random.key(7), y.shape).astype(dtype)
        grad = jax.grad(lambda z: jnp.sum((relu_max_pool_3x3_s2(z) * weights).astype(jnp.float32)))(x)
        want = jax.grad(lambda z: jnp.sum((separate(z) * weights).astype(jnp.float32)))(x)
        np.testing.assert_array_equal(np.asarray(grad, np.float32), np.asarray(want, np.float32))
    # A window whose max is negative sends nothing back; a positive one sends to its first maximum.
    x = jnp.array([[-3.0, -1.0], [-1.0, -2.0]])[None, :, :, None]
    np.testing.assert_array_equal(jax.grad(lambda z: relu_max_pool_3x3_s2(z).sum())(x), 0.0)
    grad = jax.grad(lambda z: relu_max_pool_3x3_s2(z).sum())(-x)
    np.testing.assert_array_equal(grad[0, :, :, 0], [[1.0, 0.0], [0.0, 0.0]])


def test_resnet_stem_fused_pool_is_the_same_function():
    images = jax.random.uniform(jax.random.key(0), (2, 40, 56, 3))
    variables = resnet.ResNet18().init(jax.random.key(1), images)

    def loss(params, stem_pool):
        model = resnet.ResNet18(kernels=KernelConfig(stem_pool=stem_pool))
        return jnp.sum(model.apply({**variables, "params": params}, images) ** 2)

    fused_value, fused_grad = jax.value_and_grad(loss)(variables["params"], "fused")
    value, grad = jax.value_and_grad(loss)(variables["params"], "separate")
    np.testing.assert_allclose(fused_value, value, rtol=1e-6)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6), fused_grad, grad)


def test_load_torchvision_pth_and_safetensors(tmp_path):
    state_dict = _torchvision_state_dict(seed=3)
    pth = tmp_path / "resnet18-test.pth"
    write_torch_pth(pth, state_dict)
    st = tmp_path / "resnet18-test.safetensors"
    write_safetensors(st, {k: v for k, v in state_dict.items() if not k.endswith("num_batches_tracked")})
    from_pth = torchvision_io.load_torchvision_resnet18(pth)
    from_st = torchvision_io.load_torchvision_resnet18(st)
    want = torchvision_io.torchvision_to_flax(state_dict)
    for got in (from_pth, from_st):
        assert jax.tree.structure(got) == jax.tree.structure(want)
        jax.tree.map(np.testing.assert_array_equal, got, want)
    # conv1: torch (O, I, kh, kw) -> Flax (kh, kw, I, O)
    np.testing.assert_array_equal(from_pth["params"]["conv1"]["kernel"][2, 5, 1, 7],
                                  state_dict["conv1.weight"][7, 1, 2, 5])
    np.testing.assert_array_equal(torchvision_io.flax_to_torchvision(from_pth)["layer3.0.downsample.0.weight"],
                                  state_dict["layer3.0.downsample.0.weight"])


def test_missing_extra_or_misshapen_tensors_are_named(tmp_path):
    state_dict = _torchvision_state_dict()
    incomplete = dict(state_dict)
    del incomplete["layer2.0.downsample.1.running_var"]
    with pytest.raises(ValueError, match=r"layer2\.0\.downsample\.1\.running_var"):
        torchvision_io.torchvision_to_flax(incomplete, source="mine.pth")
    wrong = dict(state_dict)
    wrong["layer1.0.conv1.weight"] = np.zeros((64, 64, 1, 3), np.float32)
    with pytest.raises(ValueError, match=r"mine\.pth: layer1\.0\.conv1\.weight has shape \(64, 64, 1, 3\)"):
        torchvision_io.torchvision_to_flax(wrong, source="mine.pth")
    extra = dict(state_dict, **{"layer5.0.conv1.weight": np.zeros(1, np.float32)})
    with pytest.raises(ValueError, match="layer5"):
        torchvision_io.torchvision_to_flax(extra)
    prefixed = {f"model.backbone.{k}": v for k, v in state_dict.items()}
    got = torchvision_io.torchvision_to_flax(prefixed, prefix="model.backbone.")
    np.testing.assert_array_equal(got["params"]["layer4_1"]["conv2"]["kernel"],
                                  state_dict["layer4.1.conv2.weight"].transpose(2, 3, 1, 0))
