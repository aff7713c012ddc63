"""RowSparseAdam: torch's Adam where rows have gradients, untouched rows left alone, torch's state layout."""

from __future__ import annotations

import pytest
import torch

from toolkit.optim import RowSparseAdam


def _grads(steps, shape, seed=0, drop=0.0):
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(steps):
        grad = torch.randn(*shape, generator=g)
        if drop:
            grad[torch.rand(shape[0], generator=g) < drop] = 0.0
        out.append(grad)
    return out


def _run(opt_cls, grads, group_extra=None, **kw):
    p = torch.nn.Parameter(torch.linspace(-1, 1, grads[0].numel()).view_as(grads[0]).clone())
    opt = opt_cls([{"params": [p], **(group_extra or {})}], lr=0.05, **kw)
    for grad in grads:
        p.grad = grad.clone()
        opt.step()
    return p.detach(), opt


@pytest.mark.parametrize("fused", [False, True])
def test_without_sparse_groups_it_is_torch_adam_bit_for_bit(fused):
    grads = _grads(6, (50, 3))
    a, _ = _run(torch.optim.Adam, grads, fused=fused)
    b, _ = _run(RowSparseAdam, grads, fused=fused)
    assert torch.equal(a, b)


def test_sparse_rows_match_adam_where_every_row_has_a_gradient():
    grads = _grads(8, (40, 4), seed=1)
    a, ref = _run(torch.optim.Adam, grads)
    b, opt = _run(RowSparseAdam, grads, {"skip_zero_rows": True})
    assert torch.allclose(a, b, rtol=1e-5, atol=1e-6)
    p_ref, p = ref.param_groups[0]["params"][0], opt.param_groups[0]["params"][0]
    assert torch.allclose(ref.state[p_ref]["exp_avg_sq"], opt.state[p]["exp_avg_sq"], rtol=1e-6)


def test_rows_without_a_gradient_keep_their_values_and_moments():
    grads = _grads(5, (30, 2), seed=2, drop=0.5)
    p = torch.nn.Parameter(torch.zeros(30, 2))
    opt = RowSparseAdam([{"params": [p], "skip_zero_rows": True}], lr=0.1)
    for grad in grads:
        before = p.detach().clone()
        m_before = opt.state[p]["exp_avg"].clone() if opt.state[p] else torch.zeros(30, 2)
        p.grad = grad
        opt.step()
        idle = (grad == 0).all(dim=1)
        assert 0 < int(idle.sum()) < 30
        assert torch.equal(p.detach()[idle], before[idle]) and torch.equal(opt.state[p]["exp_avg"][idle], m_before[idle])
        assert bool((p.detach()[~idle] != before[~idle]).any(dim=1).all())
    # plain Adam moves the idle rows by momentum: the two differ
    a, _ = _run(torch.optim.Adam, grads)
    b, _ = _run(RowSparseAdam, grads, {"skip_zero_rows": True})
    assert not torch.allclose(a, b)


def test_state_loads_into_torch_adam_and_bad_groups_are_refused():
    grads = _grads(3, (10, 2))
    _, opt = _run(RowSparseAdam, grads, {"skip_zero_rows": True})
    p = torch.nn.Parameter(torch.zeros(10, 2))
    plain = torch.optim.Adam([{"params": [p], "skip_zero_rows": True}], lr=0.05)
    plain.load_state_dict(opt.state_dict())
    assert float(plain.state[p]["step"]) == 3.0
    with pytest.raises(ValueError, match="rows, channels"):
        RowSparseAdam([{"params": [torch.nn.Parameter(torch.zeros(3))], "skip_zero_rows": True}])
    with pytest.raises(ValueError, match="weight_decay"):
        RowSparseAdam([{"params": [torch.nn.Parameter(torch.zeros(3, 1))], "skip_zero_rows": True, "weight_decay": 0.1}])
