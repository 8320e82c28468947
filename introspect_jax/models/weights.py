"""ImageNet weights for an AlexNet stack, loaded from files the user gives (never downloaded).

Two sources are understood:

* ``layout="caffe"``: the widely used ``bvlc_alexnet.npy`` conversion of the Caffe model, a
  pickled dict ``{"conv1": [W, b], ..., "fc8": [W, b]}`` with conv kernels ``(kh, kw, cin/g,
  cout)`` (TensorFlow HWIO) and fc kernels ``(in, out)``, fc6's input in (h, w, c) order. The
  pickle is read by a restricted unpickler (:func:`introspect_jax.artifacts.load_data_pickle`)
  that admits numpy arrays and dtypes, dicts, lists, tuples, strings and numbers only: a file
  naming any other class is refused (:class:`WeightFileError` naming the file and the class)
  before anything in it runs. ``np.load(allow_pickle=True)`` is never used.
* ``layout="torchvision"``: a torchvision ``alexnet`` state dict, saved as ``.pth`` (torch is
  imported only then, ``torch.load(weights_only=True)``: tensors only, no code) or as ``.npz``
  (``np.load`` without pickles) with the same keys (``features.0.weight`` ... ,
  ``classifier.4.bias``). Conv kernels are OIHW and fc6's input is in (c, h, w) order; both
  are converted to this package's NHWC layout.

:func:`load_imagenet_weights` returns a parameter subtree for :class:`AlexNetStack` (conv1-5
and optionally fc6-7), checked layer by layer against the expected shapes;
:func:`merge_stack_params` drops it into a model's parameters (e.g. under ``spatial``);
:func:`cross_modality_conv1` turns an RGB conv1 into one for a 2L-channel flow stack (average
over RGB, replicate over the channels: Wang et al.'s cross-modality initialisation).
"""

from __future__ import annotations

import os
import zipfile
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np

from introspect_jax.artifacts import (
    ArtifactError,
    UnsafePickleError,
    load_artifact,
    load_data_pickle,
    save_artifact,
)
from introspect_jax.models.alexnet import (
    CONV_NAMES,
    FC_NAMES,
    StackConfig,
    TwoStackConfig,
    abstract_stack_params,
    stack_input_size,
)

# torchvision alexnet state-dict prefixes of each layer.
_TORCH_KEYS = {
    "conv1": "features.0",
    "conv2": "features.3",
    "conv3": "features.6",
    "conv4": "features.8",
    "conv5": "features.10",
    "fc6": "classifier.1",
    "fc7": "classifier.4",
}


class WeightFileError(ArtifactError):
    """A weight file that cannot be read or does not match the network (the message names
    the file)."""


def _read_caffe_npy(path: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    try:
        raw = load_data_pickle(path)  # a restricted unpickler: nothing in the file is run
    except UnsafePickleError as e:
        raise WeightFileError(str(e)) from e
    except (OSError, ArtifactError) as e:
        raise WeightFileError(f"{path}: cannot read as a bvlc_alexnet .npy dict ({e})") from e
    data = (
        raw.item() if isinstance(raw, np.ndarray) and raw.dtype.hasobject and raw.ndim == 0 else raw
    )
    if not isinstance(data, Mapping):
        raise WeightFileError(f"{path}: expected a pickled dict {{'conv1': [W, b], ...}}")
    out = {}
    for name, value in data.items():
        if isinstance(value, Mapping):  # some conversions store {"weights": W, "biases": b}
            value = (value.get("weights"), value.get("biases"))
        if not isinstance(value, list | tuple) or len(value) != 2:
            raise WeightFileError(f"{path}: layer {name!r} is not a [W, b] pair")
        out[str(name)] = (np.asarray(value[0], np.float32), np.asarray(value[1], np.float32))
    return out


def _read_torch_state(path: str) -> dict[str, np.ndarray]:
    if path.endswith(".npz"):
        try:
            with np.load(path) as z:
                return {k: np.asarray(z[k], np.float32) for k in z.files}
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
            raise WeightFileError(f"{path}: cannot read as .npz ({e})") from e
    try:
        import torch
    except ImportError as e:
        raise WeightFileError(
            f"{path}: reading a .pth needs PyTorch (pip install torch), or save the state dict "
            "as .npz: np.savez(path, **{k: v.numpy() for k, v in sd.items()})"
        ) from e
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for a bad file
        raise WeightFileError(f"{path}: cannot read as a torch state dict ({e})") from e
    if isinstance(sd, Mapping) and "state_dict" in sd:
        sd = sd["state_dict"]
    if not isinstance(sd, Mapping):
        raise WeightFileError(f"{path}: expected a state dict, got {type(sd).__name__}")
    return {k: v.detach().cpu().float().numpy() for k, v in sd.items()}


def _torch_to_stack(sd: Mapping[str, np.ndarray], path: str, names: tuple[str, ...]) -> dict:
    out = {}
    for name in names:
        prefix = _TORCH_KEYS[name]
        try:
            w, b = sd[prefix + ".weight"], sd[prefix + ".bias"]
        except KeyError as e:
            raise WeightFileError(f"{path}: layer {name}: missing key {e.args[0]!r}") from e
        if name.startswith("conv"):
            if w.ndim != 4:
                raise WeightFileError(f"{path}: layer {name}: expected OIHW kernel, got {w.shape}")
            w = w.transpose(2, 3, 1, 0)  # OIHW -> HWIO
        elif name == "fc6":
            conv5 = sd.get(_TORCH_KEYS["conv5"] + ".weight")
            c = conv5.shape[0] if conv5 is not None else 256  # channels of pool5
            hw = int(round((w.shape[1] // c) ** 0.5)) if w.ndim == 2 else 0
            if w.ndim != 2 or w.shape[1] != c * hw * hw:
                raise WeightFileError(
                    f"{path}: layer fc6 kernel: shape {w.shape} does not fit a pool5 of "
                    f"{c} channels on a square grid"
                )
            # (out, c, h, w) -> (h, w, c, out) so that an NHWC flatten feeds it.
            w = w.reshape(w.shape[0], c, hw, hw).transpose(2, 3, 1, 0).reshape(-1, w.shape[0])
        else:
            w = w.T
        out[name] = {"kernel": w, "bias": b}
    return out


def load_imagenet_weights(
    path: str | os.PathLike,
    layout: str = "caffe",
    *,
    include_fc: bool = False,
    config: StackConfig | None = None,
    in_channels: int = 3,
    image_size: int | None = None,
) -> dict[str, dict[str, np.ndarray]]:
    """Reads ImageNet AlexNet weights into an :class:`AlexNetStack` parameter subtree.

    Args:
      path: ``bvlc_alexnet.npy`` (layout ``caffe``) or a torchvision state dict ``.pth``/``.npz``
        (layout ``torchvision``).
      layout: ``"caffe"`` or ``"torchvision"``; must match the stack the weights go into.
      include_fc: also return fc6 and fc7 (only meaningful at the standard input size).
      config: the stack's config, used to check shapes (default: full width, this layout).
      in_channels: input channels the shapes are checked against (3 for RGB).
      image_size: input size the fc6 shape is checked against (default 227 / 224).
    Returns:
      ``{"conv1": {"kernel", "bias"}, ...}`` float32 numpy arrays in this package's layout.
    Raises:
      FileNotFoundError: ``path`` does not exist.
      WeightFileError: unreadable file, missing layer, or a shape that does not match,
        naming the layer and both shapes.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"weight file not found: {path}")
    config = config or StackConfig(layout=layout)
    if config.layout != layout:
        raise ValueError(f"layout={layout!r} but the stack config has layout={config.layout!r}")
    names = CONV_NAMES + (FC_NAMES if include_fc else ())
    if layout == "caffe":
        raw = _read_caffe_npy(path)
        params = {}
        for name in names:
            if name not in raw:
                raise WeightFileError(f"{path}: layer {name} missing (has {sorted(raw)})")
            params[name] = {"kernel": raw[name][0], "bias": raw[name][1]}
    elif layout == "torchvision":
        params = _torch_to_stack(_read_torch_state(path), path, names)
    else:
        raise ValueError(f"unknown layout {layout!r}; use 'caffe' or 'torchvision'")

    expected = abstract_stack_params(config, in_channels, image_size or stack_input_size(layout))
    for name in names:
        for leaf in ("kernel", "bias"):
            want = tuple(expected[name][leaf].shape)
            got = tuple(params[name][leaf].shape)
            if want != got:
                raise WeightFileError(
                    f"{path}: layer {name} {leaf}: the file has shape {got}, the {layout} stack "
                    f"expects {want}"
                )
            if not np.all(np.isfinite(params[name][leaf])):
                raise WeightFileError(f"{path}: layer {name} {leaf} has non-finite values")
    return params


def cross_modality_conv1(kernel: np.ndarray | jax.Array, in_channels: int) -> np.ndarray:
    """An RGB conv1 kernel (kh, kw, 3, cout) turned into one for ``in_channels`` flow channels.

    Averages over the RGB input channels and replicates over ``in_channels``; the response to a
    constant input is unchanged up to the factor ``in_channels / 3``, which is divided out.
    """
    kernel = np.asarray(kernel, np.float32)
    if kernel.ndim != 4 or kernel.shape[2] != 3:
        raise ValueError(f"expected an RGB conv1 kernel (kh, kw, 3, cout), got {kernel.shape}")
    mean = kernel.mean(axis=2, keepdims=True)
    return np.repeat(mean * (3.0 / in_channels), in_channels, axis=2)


def merge_stack_params(params: Any, pretrained: Mapping[str, Any], stack: str) -> Any:
    """Returns ``params`` with ``params[stack][layer]`` replaced by ``pretrained[layer]``.

    Checks every shape; a temporal stack's conv1 is converted with
    :func:`cross_modality_conv1` when the pretrained kernel is RGB and the stack's is not.
    """
    if stack not in params:
        raise KeyError(f"model parameters have no stack {stack!r} (have {sorted(params)})")
    new_stack = dict(params[stack])
    for layer, leaves in pretrained.items():
        if layer not in new_stack:
            raise KeyError(f"stack {stack!r} has no layer {layer!r}")
        new_leaves = dict(new_stack[layer])
        for leaf, value in leaves.items():
            target = new_stack[layer][leaf]
            value = np.asarray(value, np.float32)
            if layer == "conv1" and leaf == "kernel" and value.shape[2] != target.shape[2]:
                value = cross_modality_conv1(value, target.shape[2])
            if tuple(value.shape) != tuple(target.shape):
                raise WeightFileError(
                    f"{stack}/{layer}/{leaf}: pretrained shape {value.shape} != model {target.shape}"
                )
            new_leaves[leaf] = jax.numpy.asarray(value, target.dtype)
        new_stack[layer] = new_leaves
    out = dict(params)
    out[stack] = new_stack
    return out


def load_spatial_stack(path: str | os.PathLike, layout: str, model: TwoStackConfig) -> dict:
    """ImageNet AlexNet conv1-5 from ``path`` for the spatial stack of a two-stack ``model``
    (:func:`load_imagenet_weights` at the model's stack config and input size)."""
    return load_imagenet_weights(path, layout, config=model.spatial, image_size=model.image_size)


def with_pretrained_stacks(params: Mapping[str, Any], *, spatial=None, temporal=None) -> dict:
    """A two-stack network's ``params`` with the given pretrained stacks merged in
    (:func:`merge_stack_params`; None leaves that stack as initialised)."""
    out = dict(params)
    if spatial is not None:
        out = merge_stack_params(out, spatial, "spatial")
    if temporal is not None:
        out = merge_stack_params(out, temporal, "temporal")
    return out


# ---------------------------------------------------------------------------------------------
# The pretrained temporal stack (pretrain_flow.py -> train_introspection.py).

TEMPORAL_STACK_FILE = "temporal_stack.msgpack"
TEMPORAL_STACK_META = "temporal_stack.json"


def save_temporal_stack(
    directory: str | os.PathLike, params: Mapping[str, Any], meta: Mapping[str, Any]
) -> str:
    """Writes a temporal stack's parameters (flax msgpack) and what they expect (JSON).

    Args:
      directory: where (the pretraining run folder).
      params: the ``temporal`` subtree (conv1-5, fc6, fc7) of a trained model.
      meta: ``{"stack": StackConfig dict, "image_size", "flow_length", "bound",
        "mean_subtraction", ...}``: the input the stack was trained on.
    Returns:
      The path of the parameter file. Both files are written to temporary names first.
    """
    return str(
        save_artifact(
            directory,
            dict(params),
            meta,
            params_file=TEMPORAL_STACK_FILE,
            meta_file=TEMPORAL_STACK_META,
        )
    )


def load_temporal_stack(path: str | os.PathLike) -> tuple[dict, dict]:
    """Reads :func:`save_temporal_stack`'s files: ``path`` is the folder or the msgpack file.

    Returns:
      ``(params, meta)``: the stack's parameter tree (NumPy arrays) and its JSON metadata.
    Raises:
      WeightFileError: missing or unreadable files (named).
    """
    try:
        params, meta, pfile = load_artifact(
            path,
            params_file=TEMPORAL_STACK_FILE,
            meta_file=TEMPORAL_STACK_META,
            written_by="run pretrain_flow.py",
        )
    except ArtifactError as e:
        raise WeightFileError(f"temporal stack: {e}") from e
    if not isinstance(params, dict) or "conv1" not in params:
        raise WeightFileError(f"temporal stack {pfile}: no conv1 in the parameters")
    return params, meta
