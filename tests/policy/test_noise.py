"""``SeededNoise`` against torch's own CPU generator: the same normals, the same state bytes.

torch is the independent implementation here: every draw is compared with
``torch.randn(shape, generator=torch.Generator().manual_seed(seed))`` in the same sequence.
"""

import numpy as np
import pytest
import torch

from reconvla_ur5.policy.noise import (
    SeededNoise,
    normal,
    set_state_bytes,
    state_bytes,
    torch_normal,
)

TOL = 1e-6  # float32 rounding of log / cos / sin (torch's AVX2 polynomials vs numpy's)
SHAPES = [(10, 8, 7), (1, 8, 7), (40, 8, 7), (3, 5), (1,), (7,), (16,), (17,), (31,), (2, 3), (1, 50, 32)]


@pytest.mark.parametrize("seed", [0, 7, 123456789, 2**32 + 3, 2**63 - 1, -5])
def test_draws_follow_torchs_stream(seed):
    g, s = torch.Generator().manual_seed(seed), SeededNoise(seed)
    for shape in SHAPES * 2:  # the tail re-draw and the cached double sample, in sequence
        want = torch.randn(shape, generator=g).numpy()
        got = s.normal(shape)
        assert got.shape == want.shape and got.dtype == np.float32
        np.testing.assert_allclose(got, want, rtol=0, atol=TOL)
        assert s.torch_state() == g.get_state().numpy().tobytes()  # advanced exactly as torch


def test_state_bytes_cross_both_ways():
    g = torch.Generator().manual_seed(11)
    torch.randn(5, generator=g)  # leaves a cached second sample of the small-size path
    s = SeededNoise(0)
    set_state_bytes(s, state_bytes(g))
    np.testing.assert_allclose(s.normal((3,)), torch.randn(3, generator=g).numpy(), atol=TOL)
    np.testing.assert_allclose(s.normal((100,)), torch.randn(100, generator=g).numpy(), atol=TOL)
    back = torch.Generator()
    set_state_bytes(back, state_bytes(s))
    np.testing.assert_allclose(torch.randn(30, generator=back).numpy(), s.normal((30,)), atol=TOL)


def test_the_helpers_take_either_generator():
    a = normal(SeededNoise(3), (2, 8, 7))
    b = normal(torch.Generator().manual_seed(3), (2, 8, 7))
    c = torch_normal(SeededNoise(3), (2, 8, 7))
    assert isinstance(c, torch.Tensor) and c.dtype == torch.float32
    np.testing.assert_allclose(a, b, atol=TOL)
    np.testing.assert_array_equal(a, c.numpy())


def test_bytes_that_are_not_a_state_are_refused():
    s = SeededNoise(0)
    with pytest.raises(ValueError, match="5056 bytes, got 12"):
        s.set_torch_state(b"not a state!")
    bad = bytearray(s.torch_state())
    bad[8:12] = (10_000).to_bytes(4, "little")  # `left` beyond the twister's 624 words
    with pytest.raises(ValueError, match="out of range"):
        s.set_torch_state(bytes(bad))
    before = s.torch_state()
    assert s.normal((16,)).shape == (16,) and s.torch_state() != before  # still usable
