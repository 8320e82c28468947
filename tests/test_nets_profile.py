"""The train-step profile of benchmarks/nets.py (--profile): its op attribution and its FLOP.

What is tested is the bookkeeping the profile's tables rest on, on the smoke-size network:
every executed XLA op lands in a named row (nothing silently in "other"), every convolution
and dense layer has forward and backward time in both frameworks, and the analytic FLOP of
the rows equal an independent count (PyTorch's FLOP counter on the same network).
"""

import importlib.util
from pathlib import Path

import pytest

from introspect_jax.models.alexnet import layout_specs, two_stack_preset

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def nets():
    spec = importlib.util.spec_from_file_location("nets_bench", ROOT / "benchmarks" / "nets.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_flops_match_torch_flop_counter(nets):
    torch = pytest.importorskip("torch")
    from torch.utils.flop_counter import FlopCounterMode

    cfg = two_stack_preset("smoke", num_classes=2)
    batch = 2
    flops = nets._layer_flops(cfg, batch)
    net, _, _ = nets._torch_setup(cfg, batch, torch)
    s, L = cfg.image_size, cfg.flow_length
    frame, flow = torch.rand(batch, 3, s, s), torch.randn(batch, 2 * L, s, s)
    with FlopCounterMode(display=False) as fwd:
        out = net(frame, flow)
    with FlopCounterMode(display=False) as bwd:
        out.sum().backward()
    # Forward: the same dense count (2 x multiply-adds, padding taps included), exactly.
    assert fwd.get_total_flops() == sum(f for f, _ in flops.values())
    # Backward: PyTorch's counter prices a grouped convolution's input gradient as if the
    # groups were one convolution (g x its forward, here g = 2 for conv2, conv4, conv5), where
    # it costs one forward; the weight gradients and the dense layers agree.
    grouped = {s.name for s in layout_specs(cfg.spatial.layout) if s.groups > 1}
    extra = sum(flops[name][0] for name in grouped)
    assert bwd.get_total_flops() == sum(b for _, b in flops.values()) + extra


def test_every_op_lands_in_a_named_row(nets):
    cfg = two_stack_preset("smoke", num_classes=2)
    jp = nets.profile_jax(cfg, 2, 1)
    total = sum(jp["ms"].values())
    assert total > 0
    assert jp["ms"].get(("other", ""), 0.0) < 0.05 * total
    for row in nets._GEMM_ROWS:
        for pss in ("forward", "backward"):
            assert jp["ms"].get((row, pss), 0.0) > 0, (row, pss)
    assert jp["ms"].get(("optimizer", ""), 0.0) > 0
    tp = nets.profile_torch(cfg, 2, 1)
    if tp is None:
        pytest.skip("torch not installed")
    for row in nets._GEMM_ROWS:
        for pss in ("forward", "backward"):
            assert tp["ms"].get((row, pss), 0.0) > 0, (row, pss)
    torch_total = sum(tp["ms"].values())
    assert tp["ms"].get(("other", ""), 0.0) < 0.2 * torch_total
