"""AlexNet stacks: shapes, parameter counts, names, dropout, layers vs independent references."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from introspect_jax.models import alexnet as A


def _init(module, *xs):
    return module.init(jax.random.PRNGKey(0), *xs)["params"]


def test_caffe_parameter_counts():
    p = A.abstract_stack_params(A.StackConfig(), 3, 227)
    assert A.count_params(p) == 56_868_224
    assert A.count_params(p["conv1"]) == 34_944
    assert p["conv2"]["kernel"].shape == (5, 5, 48, 256)  # grouped: cin / 2
    p20 = A.abstract_stack_params(A.StackConfig(), 20, 227)
    assert A.count_params(p20["conv1"]) == 232_416


def test_torchvision_parameter_counts():
    p = A.abstract_stack_params(A.StackConfig(layout="torchvision"), 3, 224)
    # torchvision alexnet has 61,100,840 parameters; minus fc8 (4096 * 1000 + 1000).
    assert A.count_params(p) == 61_100_840 - 4_097_000
    assert p["conv2"]["kernel"].shape == (5, 5, 64, 192)


@pytest.mark.parametrize("layout,size", [("caffe", 227), ("torchvision", 224)])
def test_full_size_shapes(layout, size):
    stack = A.AlexNetStack(A.StackConfig(layout=layout))
    x = jax.ShapeDtypeStruct((2, size, size, 3), jnp.float32)
    (fc7, inter), _ = jax.eval_shape(lambda x: stack.init_with_output(jax.random.PRNGKey(0), x), x)
    assert fc7.shape == (2, 4096)
    assert inter["pool5"].shape == (2, 6, 6, 256)
    assert inter["conv1"].shape == (2, 55, 55, 96 if layout == "caffe" else 64)


def test_two_stack_outputs_and_names():
    cfg = A.two_stack_preset("smoke", num_classes=5)
    model = A.TwoStackAlexNet(cfg)
    s, L = cfg.image_size, cfg.flow_length
    frame = jnp.ones((3, s, s, 3))
    flow = jnp.ones((3, s, s, 2 * L))
    params = _init(model, frame, flow)
    assert set(params) == {"spatial", "temporal", "fc8", "head"}
    sp = jax.tree_util.tree_flatten_with_path(params["spatial"])[0]
    names = sorted(jax.tree_util.keystr(p) for p, _ in sp)
    assert names == sorted(
        f"['{layer}']['{leaf}']"
        for layer in A.CONV_NAMES + A.FC_NAMES
        for leaf in ("bias", "kernel")
    )
    # Same names, different trees: conv1 sees 3 vs 2L input channels.
    assert params["spatial"]["conv1"]["kernel"].shape[2] == 3
    assert params["temporal"]["conv1"]["kernel"].shape[2] == 2 * L
    logits, inter = model.apply({"params": params}, frame, flow)
    assert logits.shape == (3, 5)
    assert inter["fc7_spatial"].shape == (3, cfg.spatial.fc_dim)
    assert inter["fc7_temporal"].shape == (3, cfg.temporal.fc_dim)
    assert inter["fc8"].shape == (3, cfg.feature_dim)


def test_two_stack_rejects_wrong_flow_channels():
    cfg = A.two_stack_preset("smoke")
    model = A.TwoStackAlexNet(cfg)
    s = cfg.image_size
    with pytest.raises(ValueError, match="flow_length"):
        _init(model, jnp.ones((1, s, s, 3)), jnp.ones((1, s, s, 7)))


def test_dropout_only_when_training():
    stack = A.AlexNetStack(A.tiny_stack())
    x = jax.random.uniform(jax.random.PRNGKey(1), (2, 67, 67, 3))
    v = stack.init(jax.random.PRNGKey(0), x)
    e1, _ = stack.apply(v, x)
    e2, _ = stack.apply(v, x, train=False)
    np.testing.assert_array_equal(e1, e2)  # the same code path twice: bit-identical
    t1, _ = stack.apply(v, x, train=True, rngs={"dropout": jax.random.PRNGKey(2)})
    t2, _ = stack.apply(v, x, train=True, rngs={"dropout": jax.random.PRNGKey(3)})
    # Dropout zeroes about half the units: O(1) differences, far outside allclose's 1e-5.
    assert not np.allclose(t1, e1)
    assert not np.allclose(t1, t2)
    # Inverted dropout: about half the units zeroed, the rest scaled by 2.
    nz = np.asarray(e1) > 0
    frac = np.mean(np.asarray(t1)[nz] == 0)
    assert 0.3 < frac < 0.7


def test_split_groups_equal_xla_groups():
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 13, 13, 8))
    a = A.GroupedConv(6, 3, 1, 1, groups=2, impl="split")
    b = A.GroupedConv(6, 3, 1, 1, groups=2, impl="xla")
    v = a.init(jax.random.PRNGKey(1), x)
    # 36-term float32 sums (|terms| summing to <~ 8) in another order: ~sqrt(36) eps * 8 ~ 6e-6.
    np.testing.assert_allclose(a.apply(v, x), b.apply(v, x), rtol=1e-5, atol=1e-5)
    # And a numpy loop for the grouped convolution itself.
    k = np.asarray(v["params"]["kernel"])
    xp = np.pad(np.asarray(x), ((0, 0), (1, 1), (1, 1), (0, 0)))
    ref = np.zeros((2, 13, 13, 6), np.float32)
    for g in range(2):
        for i in range(13):
            for j in range(13):
                patch = xp[:, i : i + 3, j : j + 3, 4 * g : 4 * g + 4]
                ref[..., i, j, 3 * g : 3 * g + 3] = np.einsum(
                    "nhwc,hwco->no", patch, k[..., 3 * g : 3 * g + 3]
                )
    # numpy's einsum sums the same 36 terms in its own float32 order: ~6e-6, as above.
    np.testing.assert_allclose(a.apply(v, x), ref, rtol=1e-4, atol=1e-4)


def test_lrn_matches_numpy_reference():
    x = np.random.default_rng(0).normal(size=(2, 4, 5, 11)).astype(np.float32) * 30
    ref = np.empty_like(x)
    for c in range(11):
        lo, hi = max(0, c - 2), min(11, c + 3)
        s = np.sum(x[..., lo:hi] ** 2, axis=-1)
        ref[..., c] = x[..., c] / (1 + 1e-4 / 5 * s) ** 0.75
    out = A.local_response_norm(jnp.asarray(x))
    # float32 relative error: a 5-term sum of squares, a pow and a divide: <~ 10 eps (1.2e-6).
    np.testing.assert_allclose(out, ref, rtol=1e-5)
    np.testing.assert_allclose(jax.jit(A.local_response_norm)(x), ref, rtol=1e-5)


@pytest.mark.parametrize("n", [13, 14, 27, 55, 56])
def test_max_pool_modes_against_loops(n):
    x = np.random.default_rng(n).normal(size=(1, n, n, 2)).astype(np.float32)

    def ref(ceil):
        out = -(-(n - 3) // 2) + 1 if ceil else (n - 3) // 2 + 1
        if ceil and (out - 1) * 2 >= n:
            out -= 1
        r = np.empty((1, out, out, 2), np.float32)
        for i in range(out):
            for j in range(out):
                r[0, i, j] = x[0, 2 * i : 2 * i + 3, 2 * j : 2 * j + 3].max(axis=(0, 1))
        return r

    for ceil in (True, False):
        # max selects an input value, no rounding: exact.
        np.testing.assert_array_equal(A.max_pool(jnp.asarray(x), ceil_mode=ceil), ref(ceil))


def test_adaptive_avg_pool_against_loop():
    x = np.random.default_rng(0).normal(size=(1, 8, 7, 3)).astype(np.float32)
    out = np.asarray(A.adaptive_avg_pool(jnp.asarray(x), (6, 6)))
    for i in range(6):
        for j in range(6):
            a, b = (i * 8) // 6, -(-((i + 1) * 8) // 6)
            c, d = (j * 7) // 6, -(-((j + 1) * 7) // 6)
            # Means of <= 4 values |x| < 4 summed in another order: <~ 3 roundings of sums < 12,
            # / 4: <= 5e-7 absolute, so an atol where the mean is ~0 (rtol alone could fail).
            np.testing.assert_allclose(
                out[0, i, j], x[0, a:b, c:d].mean((0, 1)), rtol=1e-5, atol=1e-6
            )


def test_multi_head_temporal_shares_trunk_names():
    cfg = A.MultiHeadConfig(
        stack=A.tiny_stack(), image_size=67, flow_length=2, heads=(("ucf101", 101), ("hmdb51", 51))
    )
    model = A.MultiHeadTemporal(cfg)
    flow = jnp.ones((2, 67, 67, 4))
    params = _init(model, flow)
    assert set(params) == {"temporal", "head_ucf101", "head_hmdb51"}
    logits, inter = model.apply({"params": params}, flow)
    assert logits["ucf101"].shape == (2, 101) and logits["hmdb51"].shape == (2, 51)
    # The trunk drops into a two-stack model with the same temporal config.
    two = A.TwoStackAlexNet(A.TwoStackConfig(A.tiny_stack(), A.tiny_stack(), 67, 2, 16, 2))
    p2 = _init(two, jnp.ones((1, 67, 67, 3)), flow[:1])
    assert jax.tree_util.tree_structure(p2["temporal"]) == jax.tree_util.tree_structure(
        params["temporal"]
    )
    shapes = lambda t: [x.shape for x in jax.tree_util.tree_leaves(t)]
    assert shapes(p2["temporal"]) == shapes(params["temporal"])


@pytest.mark.parametrize("layout", ["caffe", "torchvision"])
def test_stack_matches_pytorch_reference(layout):
    """The whole stack against the same network written in PyTorch (LRN, groups, pools)."""
    torch = pytest.importorskip("torch")
    nn = torch.nn
    cfg = A.StackConfig(layout=layout, width=0.25, fc_dim=32)
    size = 67
    stack = A.AlexNetStack(cfg)
    x = np.random.default_rng(0).uniform(size=(2, size, size, 3)).astype(np.float32)
    params = _init(stack, jnp.asarray(x))
    specs = A.layout_specs(layout)
    layers = []
    for sp in specs:
        k = np.asarray(params[sp.name]["kernel"])
        conv = nn.Conv2d(
            k.shape[2] * sp.groups, k.shape[3], sp.kernel, sp.stride, sp.padding, groups=sp.groups
        )
        conv.weight.data = torch.from_numpy(k.transpose(3, 2, 0, 1).copy())
        conv.bias.data = torch.from_numpy(np.array(params[sp.name]["bias"]))
        layers += [conv, nn.ReLU()]
        if sp.lrn:
            layers.append(nn.LocalResponseNorm(5, 1e-4, 0.75, 1.0))
        if sp.pool:
            layers.append(nn.MaxPool2d(3, 2, ceil_mode=layout == "caffe"))
    if layout == "torchvision":
        layers.append(nn.AdaptiveAvgPool2d((6, 6)))
    feats = nn.Sequential(*layers)
    with torch.no_grad():
        f = feats(torch.from_numpy(x.transpose(0, 3, 1, 2)))
        h = f.permute(0, 2, 3, 1).reshape(2, -1)  # NHWC flatten, as ours
        for name in A.FC_NAMES:
            w = torch.from_numpy(np.array(params[name]["kernel"]))
            b = torch.from_numpy(np.array(params[name]["bias"]))
            h = torch.relu(h @ w + b)
    ours, _ = stack.apply({"params": params}, jnp.asarray(x))
    # PyTorch (oneDNN) sums convs of up to 363 and fcs of up to 2304 terms in its own order:
    # ~sqrt(n) eps ~ 6e-6 relative per layer, over 7 layers: a few 1e-5 of outputs ~1.
    np.testing.assert_allclose(np.asarray(ours), h.numpy(), rtol=2e-4, atol=2e-5)


@pytest.mark.parametrize(
    "cin,cout,k,stride,pad,size,groups",
    [
        (3, 8, 11, 4, 0, 67, 1),
        (4, 8, 11, 4, 2, 70, 1),
        (8, 6, 5, 1, 2, 13, 2),
        (6, 4, 3, 1, 1, 9, 1),
    ],
)
def test_matmul_convolution_equals_xla(cin, cout, k, stride, pad, size, groups):
    x = jax.random.normal(jax.random.PRNGKey(0), (2, size, size, cin))
    a = A.GroupedConv(cout, k, stride, pad, groups=groups, impl="matmul")
    b = A.GroupedConv(cout, k, stride, pad, groups=groups, impl="xla")
    v = a.init(jax.random.PRNGKey(1), x)
    ya, yb = a.apply(v, x), jax.jit(b.apply)(v, x)
    assert ya.shape == yb.shape
    # Up to 11*11*4 = 484-term float32 sums (|terms| summing to ~14) in another order:
    # ~sqrt(484) eps * 14 ~ 4e-5.
    np.testing.assert_allclose(ya, yb, rtol=1e-4, atol=1e-4)
    ga = jax.grad(lambda v, x: jnp.sum(a.apply(v, x) ** 2), argnums=(0, 1))(v, x)
    gb = jax.grad(lambda v, x: jnp.sum(b.apply(v, x) ** 2), argnums=(0, 1))(v, x)
    # Kernel gradients: sums of <= 512 terms 2 y x with sum|terms| <= 1.1e3 (entries up to
    # 300) in another order: <~ sqrt(512) eps * 1.1e3 ~ 3e-3. Input gradients: <= 968 terms
    # 2 y k, sum|terms| <= 25: <~ 1e-4.
    np.testing.assert_allclose(
        ga[0]["params"]["kernel"], gb[0]["params"]["kernel"], rtol=1e-3, atol=3e-3
    )
    np.testing.assert_allclose(ga[1], gb[1], rtol=1e-3, atol=1e-3)


def test_bfloat16_stack_close_to_float32():
    cfg = A.StackConfig(width=0.25, fc_dim=32)
    x = jax.random.uniform(jax.random.PRNGKey(0), (2, 67, 67, 3))
    f32 = A.AlexNetStack(cfg)
    params = f32.init(jax.random.PRNGKey(1), x)
    ref, _ = f32.apply(params, x)
    for impl in ("split", "matmul"):
        out, _ = A.AlexNetStack(cfg.replace(dtype="bfloat16", conv_impl=impl)).apply(params, x)
        assert out.dtype == jnp.float32
        # bfloat16 keeps 8 significant bits (rounding 2^-9 ~ 2e-3) of inputs, weights and
        # activations through 7 layers: ~1% of the output scale; 5% allowed.
        np.testing.assert_allclose(out, ref, rtol=0.05, atol=0.05 * float(jnp.abs(ref).max()))
