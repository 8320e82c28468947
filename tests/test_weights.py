"""ImageNet weight import: both file formats round-trip; wrong shapes name the layer."""

import pickle

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from introspect_jax.models import alexnet as A
from introspect_jax.models import weights as W

SIZE = 67


def _stack_params(layout, in_ch=3):
    cfg = A.StackConfig(layout=layout, width=0.125, fc_dim=16)
    stack = A.AlexNetStack(cfg)
    params = stack.init(jax.random.PRNGKey(0), jnp.zeros((1, SIZE, SIZE, in_ch)))["params"]
    return cfg, stack, jax.tree_util.tree_map(np.asarray, params)


def _write_caffe_npy(path, params, names):
    data = {n: [params[n]["kernel"], params[n]["bias"]] for n in names}
    data["fc8"] = [np.zeros((16, 10), np.float32), np.zeros(10, np.float32)]
    with open(path, "wb") as f:
        pickle.dump(data, f, protocol=2)  # what np.save of a dict writes: a pickle


def _torch_state(params):
    sd = {}
    for name, prefix in W._TORCH_KEYS.items():
        k, b = params[name]["kernel"], params[name]["bias"]
        if name.startswith("conv"):
            k = k.transpose(3, 2, 0, 1)  # HWIO -> OIHW
        elif name == "fc6":
            c = 256 // 8  # width 1/8 of 256
            hw = int(round((k.shape[0] // c) ** 0.5))
            k = k.reshape(hw, hw, c, -1).transpose(3, 2, 0, 1).reshape(k.shape[1], -1)
        else:
            k = k.T
        sd[prefix + ".weight"] = np.ascontiguousarray(k)
        sd[prefix + ".bias"] = b
    sd["classifier.6.weight"] = np.zeros((10, 16), np.float32)
    sd["classifier.6.bias"] = np.zeros(10, np.float32)
    return sd


def _check_same(loaded, params, names):
    for n in names:
        # Loading only transposes and copies float32 values: bit-identical.
        np.testing.assert_array_equal(loaded[n]["kernel"], params[n]["kernel"])
        np.testing.assert_array_equal(loaded[n]["bias"], params[n]["bias"])


def test_caffe_npy_round_trip(tmp_path):
    cfg, stack, params = _stack_params("caffe")
    names = A.CONV_NAMES + A.FC_NAMES
    path = tmp_path / "bvlc_alexnet.npy"
    _write_caffe_npy(path, params, names)
    loaded = W.load_imagenet_weights(path, "caffe", include_fc=True, config=cfg, image_size=SIZE)
    _check_same(loaded, params, names)
    assert set(W.load_imagenet_weights(path, config=cfg, image_size=SIZE)) == set(A.CONV_NAMES)


def test_torchvision_npz_round_trip_gives_same_outputs(tmp_path):
    cfg, stack, params = _stack_params("torchvision")
    path = tmp_path / "alexnet.npz"
    np.savez(path, **_torch_state(params))
    loaded = W.load_imagenet_weights(
        path, "torchvision", include_fc=True, config=cfg, image_size=SIZE
    )
    _check_same(loaded, params, A.CONV_NAMES + A.FC_NAMES)
    x = jnp.asarray(np.random.default_rng(0).uniform(size=(1, SIZE, SIZE, 3)), jnp.float32)
    a, _ = stack.apply({"params": params}, x)
    b, _ = stack.apply({"params": loaded}, x)
    np.testing.assert_array_equal(a, b)  # the same computation on bit-identical parameters


def test_torchvision_pth_round_trip(tmp_path):
    torch = pytest.importorskip("torch")
    cfg, _, params = _stack_params("torchvision")
    path = tmp_path / "alexnet.pth"
    torch.save({k: torch.from_numpy(np.array(v)) for k, v in _torch_state(params).items()}, path)
    loaded = W.load_imagenet_weights(
        path, "torchvision", include_fc=True, config=cfg, image_size=SIZE
    )
    _check_same(loaded, params, A.CONV_NAMES + A.FC_NAMES)


def test_torchvision_real_model_state_dict_matches_torch_features(tmp_path):
    """A real torchvision-architecture state dict (built in torch) loads and gives the same pool5."""
    torch = pytest.importorskip("torch")
    nn = torch.nn
    torch.manual_seed(0)
    feats = nn.Sequential(
        nn.Conv2d(3, 64, 11, 4, 2),
        nn.ReLU(),
        nn.MaxPool2d(3, 2),
        nn.Conv2d(64, 192, 5, padding=2),
        nn.ReLU(),
        nn.MaxPool2d(3, 2),
        nn.Conv2d(192, 384, 3, padding=1),
        nn.ReLU(),
        nn.Conv2d(384, 256, 3, padding=1),
        nn.ReLU(),
        nn.Conv2d(256, 256, 3, padding=1),
        nn.ReLU(),
        nn.MaxPool2d(3, 2),
    )
    sd = {f"features.{k}": v for k, v in feats.state_dict().items()}
    for i, (o, n) in {1: (4096, 9216), 4: (4096, 4096)}.items():
        sd[f"classifier.{i}.weight"] = torch.randn(o, n) * 0.01
        sd[f"classifier.{i}.bias"] = torch.zeros(o)
    path = tmp_path / "tv.pth"
    torch.save(sd, path)
    loaded = W.load_imagenet_weights(path, "torchvision", include_fc=True)
    x = np.random.default_rng(0).uniform(size=(1, 224, 224, 3)).astype(np.float32)
    with torch.no_grad():
        f = feats(torch.from_numpy(x.transpose(0, 3, 1, 2)))
        fc6 = torch.relu(torch.flatten(f, 1) @ sd["classifier.1.weight"].T)
    stack = A.AlexNetStack(A.StackConfig(layout="torchvision"))
    _, inter = stack.apply({"params": loaded}, jnp.asarray(x))
    # PyTorch sums convs of up to 2304 and fc6's 9216 terms in its own float32 order:
    # ~sqrt(n) eps * sum|terms| (<~ 1.5) ~ 2e-5 per layer, on outputs <~ 0.08.
    np.testing.assert_allclose(
        np.asarray(inter["pool5"]), f.permute(0, 2, 3, 1).numpy(), rtol=1e-4, atol=1e-4
    )
    np.testing.assert_allclose(np.asarray(inter["fc6"]), fc6.numpy(), rtol=1e-3, atol=1e-4)


def test_wrong_shape_names_the_layer(tmp_path):
    cfg, _, params = _stack_params("caffe")
    params["conv3"]["kernel"] = np.zeros((3, 3, 7, 48), np.float32)
    path = tmp_path / "bad.npy"
    _write_caffe_npy(path, params, A.CONV_NAMES)
    with pytest.raises(W.WeightFileError, match=r"layer conv3 kernel.*\(3, 3, 7, 48\)"):
        W.load_imagenet_weights(path, "caffe", config=cfg, image_size=SIZE)
    _, _, tparams = _stack_params("torchvision")
    sd = _torch_state(tparams)
    sd["features.8.bias"] = np.zeros(5, np.float32)
    np.savez(tmp_path / "bad.npz", **sd)
    tcfg = A.StackConfig(layout="torchvision", width=0.125, fc_dim=16)
    with pytest.raises(W.WeightFileError, match="layer conv4 bias"):
        W.load_imagenet_weights(tmp_path / "bad.npz", "torchvision", config=tcfg, image_size=SIZE)


def test_missing_corrupt_and_incomplete_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.npy"):
        W.load_imagenet_weights(tmp_path / "nope.npy")
    bad = tmp_path / "corrupt.npy"
    bad.write_bytes(b"not a pickle at all")
    with pytest.raises(W.WeightFileError, match="corrupt.npy"):
        W.load_imagenet_weights(bad)
    _, _, tparams = _stack_params("torchvision")
    sd = _torch_state(tparams)
    del sd["features.3.weight"]
    np.savez(tmp_path / "partial.npz", **sd)
    with pytest.raises(W.WeightFileError, match="conv2: missing key 'features.3.weight'"):
        W.load_imagenet_weights(tmp_path / "partial.npz", "torchvision")


def test_cross_modality_conv1_and_merge():
    rgb = np.random.default_rng(0).normal(size=(11, 11, 3, 8)).astype(np.float32)
    k20 = W.cross_modality_conv1(rgb, 20)
    assert k20.shape == (11, 11, 20, 8)
    # mean * (3 / 20) vs (mean * 3) / 20 in float32: <= 3 roundings, relative: ~4e-7.
    np.testing.assert_allclose(k20[:, :, 7], rgb.mean(axis=2) * 3 / 20, rtol=1e-6)
    # Response to a constant input is preserved: 20 equal terms summed (<= 20 eps relative)
    # against a 3-term sum that may cancel (<= 2 ulp of partial sums < 7: atol 1e-6).
    np.testing.assert_allclose(k20.sum(axis=2), rgb.sum(axis=2), rtol=1e-5, atol=1e-6)

    cfg = A.two_stack_preset("smoke")
    model = A.TwoStackAlexNet(cfg)
    s, L = cfg.image_size, cfg.flow_length
    params = model.init(
        jax.random.PRNGKey(0), jnp.zeros((1, s, s, 3)), jnp.zeros((1, s, s, 2 * L))
    )["params"]
    pre = {"conv1": jax.tree_util.tree_map(np.asarray, params["spatial"]["conv1"])}
    pre["conv1"]["kernel"] = pre["conv1"]["kernel"] + 1.0
    merged = W.merge_stack_params(params, pre, "temporal")
    got = np.asarray(merged["temporal"]["conv1"]["kernel"])
    # merge calls the same numpy function on the same kernel: exact (default rtol 1e-7).
    np.testing.assert_allclose(got, W.cross_modality_conv1(pre["conv1"]["kernel"], 2 * L))
    np.testing.assert_array_equal(  # the spatial stack is left as it was: identical
        merged["spatial"]["conv1"]["kernel"], params["spatial"]["conv1"]["kernel"]
    )
