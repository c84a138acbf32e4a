"""The two attention backends of the CDiT layers compute the same function."""

import pytest
import torch

from arforcing.models import CDiT_models
from arforcing.models.layers import attention, attention_backend


def test_math_backend_equals_sdpa_in_a_cdit_forward():
    g = torch.Generator().manual_seed(0)
    model = CDiT_models["CDiT-N/2"](input_size=8, context_size=2, in_channels=4, generator=g).eval()
    with torch.no_grad():
        for p in model.parameters():  # the init zeroes the output layer; make the output depend on attention
            p.normal_(0.0, 0.05, generator=g)
    x, x_cond = torch.randn(3, 4, 8, 8, generator=g), torch.randn(3, 2, 4, 8, 8, generator=g)
    t, y, rel_t = torch.tensor([1, 500, 999]), torch.rand(3, 3, generator=g), torch.full((3,), 1 / 128)
    with torch.no_grad():
        cond = model.condition(x_cond, y, rel_t)
        sdpa = model(x, t, cond)
        with attention_backend("math"):
            math_out = model(x, t, cond)
        again = model(x, t, cond)  # the context manager restored the default
    assert sdpa.abs().max() > 1e-2  # a non-trivial output
    torch.testing.assert_close(math_out, sdpa, rtol=1e-5, atol=1e-5)
    assert torch.equal(again, sdpa)


def test_attention_kernel_shapes_and_bad_backend():
    q, k = torch.randn(2, 3, 5, 4), torch.randn(2, 3, 7, 4)
    with attention_backend("math"):
        out = attention(q, k, k)
    assert out.shape == (2, 3, 5, 4)
    with pytest.raises(ValueError, match="attention backend 'flash'"), attention_backend("flash"):
        pass
