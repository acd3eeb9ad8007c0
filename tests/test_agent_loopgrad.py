"""Deferred weight gradients of the RSSM's observe loop equal autograd's per-step sums."""

from __future__ import annotations

import pytest
import torch

from microdreamer.agent import AgentConfig
from microdreamer.agent.loopgrad import deferred_weight_grads
from microdreamer.agent.nets import BlockLinear, Linear
from microdreamer.agent.world_model import RSSM

torch.set_num_threads(2)


def observe_grads(rssm: RSSM, defer: bool, amp: bool, seed: int = 0
                  ) -> dict[str, torch.Tensor]:
    torch.manual_seed(seed)
    b, t = 3, 7
    emb = torch.randn(b, t, 20)
    act = torch.randn(b, t, 2)
    first = torch.zeros(b, t, dtype=torch.bool)
    first[:, 0] = True
    first[1, 4] = True  # an episode start inside the sequence
    layers = rssm.loop_layers if defer else (lambda: [])
    rssm.zero_grad(set_to_none=True)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp):
        original = rssm.loop_layers
        rssm.loop_layers = layers
        try:
            deters, stochs, post = rssm.observe(
                rssm.embed_in(emb), rssm.action_in(act), first,
                torch.zeros(b, rssm.deter), torch.zeros(b, rssm.stoch_dim))
        finally:
            rssm.loop_layers = original
        loss = (deters.float().sin().sum() + (stochs.float() * torch.arange(
            stochs.shape[-1])).sum() + post.float().square().sum())
    loss.backward()
    return {k: p.grad.clone() for k, p in rssm.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("gru", ["block", "layernorm"])
def test_deferred_grads_equal_autograd_float32(gru):
    cfg = AgentConfig.from_preset("size1m", deter=32, hidden=16, stoch=4, classes=5, blocks=4,
                                  gru=gru)
    rssm = RSSM(cfg, act_dim=2, embed_dim=20)
    ref = observe_grads(rssm, defer=False, amp=False)
    got = observe_grads(rssm, defer=True, amp=False)
    assert set(got) == set(ref)
    for name in ref:
        torch.testing.assert_close(got[name], ref[name], rtol=1e-4, atol=1e-5, msg=name)
    deferred = {id(m.weight) for m in rssm.loop_layers()}
    assert len(deferred) == (7 if gru == "block" else 5)
    assert all(m.deferred is None for m in rssm.loop_layers())  # cleared after the loop


def test_deferred_grads_under_bf16_autocast_match_closely():
    cfg = AgentConfig.from_preset("size1m", deter=64, hidden=32, stoch=4, classes=8, blocks=8)
    rssm = RSSM(cfg, act_dim=2, embed_dim=20)
    ref = observe_grads(rssm, defer=False, amp=True)
    got = observe_grads(rssm, defer=True, amp=True)
    for name in ref:
        scale = ref[name].abs().max().clamp(min=1e-6)
        err = (got[name] - ref[name]).abs().max() / scale
        # both are bf16 products; the per-step version also rounds each partial sum to bf16
        assert err < 0.05, (name, float(err))


def test_deferral_is_off_without_gradients_and_a_retained_graph_backprops_twice():
    lin = Linear(4, 3)
    block = BlockLinear(4, 6, 2)
    with torch.no_grad(), deferred_weight_grads([lin, block]):
        assert lin.deferred is None and block.deferred is None
    x = torch.randn(5, 4)
    ref = torch.autograd.grad(((lin(x) ** 2).sum() + (block(x) ** 2).sum()),
                              [lin.weight, lin.bias, block.weight, block.bias])
    with deferred_weight_grads([lin, block]):
        out = (lin(x) ** 2).sum() + (block(x) ** 2).sum()
    for _ in range(2):  # each backward pass collects its own steps
        got = torch.autograd.grad(out, [lin.weight, lin.bias, block.weight, block.bias],
                                  retain_graph=True)
        for a, b in zip(got, ref, strict=True):
            torch.testing.assert_close(a, b)
