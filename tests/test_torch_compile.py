"""torch.compile of training steps that call the ADL loss (issue #14), on CPU.

Tracing is checked with ``fullgraph=True`` (a graph break is an error) and
``torch._dynamo.explain`` (0 breaks), values and gradients against eager. Most tests
use the ``aot_eager`` backend: it runs dynamo and AOTAutograd (the fake-tensor
implementation and the registered backward of the custom op, the joint graph) but
no C++ code generation, which costs tens of seconds per graph on this machine; one
test compiles with inductor.

The eager numbers are themselves checked against the dense cross-entropy oracle in
``test_torch_loss.py``.
"""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from gtcompile import window_modes  # noqa: E402
from gtcompile.synthetic import sceneflow_like  # noqa: E402
from gtcompile.torch import (  # noqa: E402
    ADLLoss,
    adl_loss,
    collate_modes,
    multi_head_loss,
    smooth_l1_disparity,
)
from gtcompile.torch import _ops  # noqa: E402

pytestmark = pytest.mark.torch
D, H, W = 24, 12, 40


@pytest.fixture(autouse=True)
def _fresh_dynamo():
    torch._dynamo.reset()
    yield
    torch._dynamo.reset()


def batch(seed, B=2, holes=True):
    """Real tables: window_modes (1x9, eps 3) of synthetic SceneFlow-like maps."""
    maps = []
    for i in range(B):
        d = sceneflow_like(H, W, seed=seed * 10 + i, max_disp=D - 2).astype(np.float32)
        if holes:
            d[i, : 3 + seed] = np.nan   # invalid: NaN
            d[-1, -2:] = D + 1.0        # invalid: beyond the D candidates
        maps.append(d)
    tables = [window_modes(d, window=(1, 9), eps=3.0) for d in maps]
    gt = torch.from_numpy(np.stack(maps))
    modes = collate_modes(tables)
    assert modes.num_kept > 0
    return gt, modes


class TinyNet(torch.nn.Module):
    """A cost-volume head (B, D, H, W) and a disparity head (B, 1, H, W)."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.vol = torch.nn.Conv2d(3, D, 3, padding=1)
        self.ref = torch.nn.Conv2d(D, 1, 3, padding=1)

    def forward(self, img):
        v = self.vol(img)
        return v, self.ref(v.softmax(1)) * (D - 1)


def images(seed, B=2):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(B, 3, H, W, generator=g)


def run_step(step, net, img, gt, modes):
    net.zero_grad(set_to_none=True)
    loss = step(net, img, gt, modes)
    loss.backward()
    return loss.detach(), [None if p.grad is None else p.grad.clone() for p in net.parameters()]


def assert_same(eager, compiled):
    (le, ge), (lc, gc) = eager, compiled
    torch.testing.assert_close(lc, le, rtol=1e-6, atol=0)
    assert [g is None for g in gc] == [g is None for g in ge]
    assert any(g is not None for g in ge)
    for a, b in zip(gc, ge):
        if b is not None:
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7 * float(b.abs().max()))


# the steps a user writes: network forward plus loss, the backward outside
def step_numba(net, img, gt, modes):
    return adl_loss(net(img)[0], gt, modes)


def step_torch(net, img, gt, modes):
    return adl_loss(net(img)[0], gt, modes, implementation="torch")


_CRIT = ADLLoss(alpha=0.7, b=1.0)


def step_module(net, img, gt, modes):
    return _CRIT(net(img)[0], gt, modes)


def step_probs(net, img, gt, modes):
    return adl_loss(net(img)[0].softmax(1), gt, modes, from_logits=False)


def step_probs_torch(net, img, gt, modes):
    return adl_loss(net(img)[0].softmax(1), gt, modes, from_logits=False,
                    implementation="torch")


def step_mixed(net, img, gt, modes):
    vol, disp = net(img)
    return multi_head_loss([vol, disp, disp[:, 0]], gt, modes, weights=(1.0, 0.5, 0.3),
                           loss_fn=[adl_loss, smooth_l1_disparity, smooth_l1_disparity])


def step_mask_none(net, img, gt, modes):
    mask = gt < D - 4
    return adl_loss(net(img)[0], gt, modes, mask=mask, reduction="none").sum() / 7.0


def step_sum_no_modes(net, img, gt, modes):
    return adl_loss(net(img)[0], gt, None, reduction="sum")


STEPS = [step_numba, step_torch, step_module, step_probs, step_probs_torch, step_mixed,
         step_mask_none, step_sum_no_modes]


@pytest.mark.parametrize("step", STEPS, ids=lambda f: f.__name__)
def test_explain_counts_no_graph_break(step):
    gt, modes = batch(1)
    ex = torch._dynamo.explain(step)(TinyNet(), images(1), gt, modes)
    assert ex.graph_break_count == 0, [str(r.reason)[:300] for r in ex.break_reasons]
    assert ex.graph_count == 1


@pytest.mark.parametrize("step", STEPS, ids=lambda f: f.__name__)
def test_fullgraph_equals_eager_over_batches(step):
    """Several batches with different numbers of kept pixels and modes: the same
    values and parameter gradients as eager, and at most one recompile (the second
    batch makes the mode tensors' sizes dynamic)."""
    cnt = torch._dynamo.testing.CompileCounterWithBackend("aot_eager")
    compiled = torch.compile(step, fullgraph=True, backend=cnt)
    net = TinyNet()
    sizes = set()
    for seed in (1, 2, 3, 4):
        gt, modes = batch(seed)
        sizes.add(modes.num_mode_entries)
        img = images(seed)
        assert_same(run_step(step, net, img, gt, modes), run_step(compiled, net, img, gt, modes))
    assert len(sizes) > 1
    assert cnt.frame_count <= 2


@pytest.mark.parametrize("from_logits", [True, False])
def test_input_gradient_equals_eager(from_logits):
    gt, modes = batch(5)
    x0 = torch.randn(2, D, H, W, dtype=torch.float64)
    if not from_logits:
        x0 = x0.softmax(1)

    def f(x, gt, modes):
        return adl_loss(x, gt, modes, b=0.6, alpha=0.9, from_logits=from_logits)

    out = []
    for fn in (f, torch.compile(f, fullgraph=True, backend="aot_eager")):
        x = x0.clone().requires_grad_()
        loss = fn(x, gt, modes)
        loss.backward()
        out.append((loss.detach(), x.grad))
    torch.testing.assert_close(out[1][0], out[0][0], rtol=1e-12, atol=0)
    torch.testing.assert_close(out[1][1], out[0][1], rtol=1e-10, atol=1e-16)


def test_no_grad_and_half_precision_compile():
    gt, modes = batch(6)
    f = torch.compile(lambda x: adl_loss(x, gt, modes), fullgraph=True, backend="aot_eager")
    x = torch.randn(2, D, H, W)
    with torch.no_grad():  # fold=False: no gradient buffer work, same value
        torch.testing.assert_close(f(x), adl_loss(x, gt, modes), rtol=1e-6, atol=0)
    xb = x.to(torch.bfloat16).requires_grad_()
    xe = x.to(torch.bfloat16).requires_grad_()
    f(xb).backward()
    adl_loss(xe, gt, modes).backward()
    assert xb.grad.dtype == torch.bfloat16
    torch.testing.assert_close(xb.grad, xe.grad)


def test_disparity_head_refused_while_compiling():
    """The shape check runs at trace time. Without fullgraph dynamo falls back to eager
    and the ValueError itself propagates; with fullgraph=True dynamo reports any raised
    exception as ``Unsupported: Observed exception``, carrying the message."""
    gt, modes = batch(1)
    msg = r"\(2, 1, 12, 40\): D = 1 disparity candidate. adl_loss expects a cost volume"
    f = torch.compile(lambda x: adl_loss(x, gt, modes), backend="aot_eager")
    with pytest.raises(ValueError, match=msg):
        f(torch.randn(2, 1, H, W))
    torch._dynamo.reset()
    f = torch.compile(lambda x: adl_loss(x, gt, modes), fullgraph=True, backend="aot_eager")
    with pytest.raises(Exception, match=msg):
        f(torch.randn(2, 1, H, W))


@pytest.mark.parametrize("from_logits", [True, False])
@pytest.mark.parametrize("with_modes", [True, False])
def test_custom_op_opcheck(from_logits, with_modes):
    """torch.library.opcheck: schema, fake tensor against the real kernel, autograd
    registration, AOT dispatch with static and dynamic shapes."""
    gt, modes = batch(7)
    x = torch.randn(2, D, H, W, dtype=torch.float64)
    if not from_logits:
        x = x.softmax(1)
    x.requires_grad_()
    if with_modes:
        tabs = (modes.index, modes.offsets, modes.mu, modes.count)
    else:
        tabs = (torch.zeros(0, dtype=torch.int64), torch.zeros(1, dtype=torch.int64),
                torch.zeros(0), torch.zeros(0, dtype=torch.int32))
    mask = torch.ones(2, H, W, dtype=torch.bool)
    mask[:, :, :3] = False
    args = (x, gt, mask, *tabs, "dbscan", 0.8, 0.8, 24, from_logits, from_logits)
    torch.library.opcheck(_ops.adl_band_ce, args)


@pytest.mark.slow
def test_inductor_training_step_equals_eager():
    """The default backend (C++ code generation): a mixed-head step with ADLLoss."""
    net = TinyNet()
    crit = ADLLoss(b=0.8)

    def step(net, img, gt, modes):
        vol, disp = net(img)
        return multi_head_loss([vol, disp], gt, modes, weights=(1.0, 0.5),
                               loss_fn=[crit, smooth_l1_disparity])

    compiled = torch.compile(step, fullgraph=True)
    for seed in (1, 2):
        gt, modes = batch(seed)
        img = images(seed)
        (le, ge), (lc, gc) = run_step(step, net, img, gt, modes), run_step(compiled, net, img,
                                                                              gt, modes)
        # inductor reorders float32 reductions and fuses ops: equal to rounding
        torch.testing.assert_close(lc, le, rtol=2e-6, atol=0)
        for a, b in zip(gc, ge):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6 * float(b.abs().max()))
