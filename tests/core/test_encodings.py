"""SinusoidalEncoding against NeRF's formula written out by hand:
PE(x) = [x, sin(2^0 pi x), cos(2^0 pi x), ..., sin(2^(L-1) pi x), cos(2^(L-1) pi x)], with, for each
octave k, the d sines followed by the d cosines (the layout the module documents)."""

from __future__ import annotations

import math

import pytest
import torch

from toolkit.encodings import SinusoidalEncoding

D64 = torch.float64


def pe_by_hand(x, L, include_input=True):
    """The formula, one scalar at a time with Python's math module (float64)."""
    rows = []
    for p in x.reshape(-1, x.shape[-1]).tolist():
        row = list(p) if include_input else []
        for k in range(L):
            f = (2.0**k) * math.pi
            row += [math.sin(f * c) for c in p]
            row += [math.cos(f * c) for c in p]
        rows.append(row)
    return torch.tensor(rows, dtype=D64).reshape(*x.shape[:-1], -1)


@pytest.mark.parametrize("d, L, out", [(2, 10, 42), (3, 10, 63), (3, 4, 27), (1, 0, 1), (5, 1, 15)])
def test_out_dims(d, L, out):
    pe = SinusoidalEncoding(d, L)
    assert pe.out_dim == out == d + 2 * d * L
    assert pe(torch.rand(4, 3, d)).shape == (4, 3, out)
    assert SinusoidalEncoding(d, L, include_input=False).out_dim == 2 * d * L


@pytest.mark.parametrize("d, L", [(2, 10), (3, 10), (3, 4)])
def test_matches_formula_float32(d, L):
    g = torch.Generator().manual_seed(d * 100 + L)
    x = torch.rand(64, d, generator=g) * 2 - 1
    y = SinusoidalEncoding(d, L)(x)
    assert y.dtype == torch.float32
    ref = pe_by_hand(x.double(), L)
    # float32 cannot do better than the rounding of the argument 2^k pi x (|2^k pi x| * 2^-24 ~
    # 2^k * 1.9e-7 here); allow 5x that per octave
    tol = torch.cat([torch.full((d,), 1e-7)] + [torch.full((2 * d,), 2.0**k * 1e-6) for k in range(L)])
    err = (y.double() - ref).abs().amax(0)
    assert bool((err <= tol.double()).all()), err


@pytest.mark.parametrize("d, L", [(2, 10), (3, 4)])
def test_matches_formula_float64(d, L):
    """In float64 the encoding is as exact as float64 allows (2^k pi in double precision)."""
    g = torch.Generator().manual_seed(1)
    x = torch.rand(32, d, generator=g, dtype=D64) * 2 - 1
    y = SinusoidalEncoding(d, L).to(D64)(x)
    assert y.dtype == D64
    torch.testing.assert_close(y, pe_by_hand(x, L), atol=1e-12, rtol=0)


def test_without_input_and_l_zero():
    x = torch.tensor([[0.25, -0.5]], dtype=D64)
    y = SinusoidalEncoding(2, 3, include_input=False)(x)
    torch.testing.assert_close(y.float(), pe_by_hand(x, 3, include_input=False).float(), atol=1e-6, rtol=0)
    torch.testing.assert_close(SinusoidalEncoding(2, 0)(x), x)  # identity only


def test_known_values():
    # x = 1/4: sin(pi/4) = cos(pi/4) = 1/sqrt2, sin(pi/2) = 1, cos(pi/2) = 0, sin(pi) = 0, cos(pi) = -1
    y = SinusoidalEncoding(1, 3)(torch.tensor([[0.25]]))
    r = 1 / math.sqrt(2)
    torch.testing.assert_close(y, torch.tensor([[0.25, r, r, 1.0, 0.0, 0.0, -1.0]]), atol=1e-6, rtol=0)


def test_gradient_matches_derivative_of_formula():
    x = torch.tensor([[0.3, -0.7]], dtype=torch.float32, requires_grad=True)
    pe = SinusoidalEncoding(2, 3)
    pe(x)[0, 2 + 2 * 2 * 2 + 1].backward()  # octave k=2, sine of coordinate 1
    f = 4 * math.pi
    assert float(x.grad[0, 1]) == pytest.approx(f * math.cos(f * -0.7), rel=1e-4)
    assert float(x.grad[0, 0]) == 0.0


@pytest.mark.parametrize("L", [-1, -10])
def test_negative_l_raises(L):
    with pytest.raises(ValueError, match=r"num_frequencies"):
        SinusoidalEncoding(3, L)


@pytest.mark.parametrize("L", [2.5, "4", True])
def test_non_integer_l_raises(L):
    with pytest.raises(ValueError, match=r"num_frequencies"):
        SinusoidalEncoding(3, L)


def test_wrong_input_dim_raises():
    with pytest.raises(ValueError, match=r"\bx\b.*\(\.\.\., 3\)"):
        SinusoidalEncoding(3, 4)(torch.rand(5, 2))
