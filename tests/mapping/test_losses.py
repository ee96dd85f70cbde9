"""The fused SSIM of the training loss against kornia's reference implementation."""
import kornia
import pytest
import torch

from gsplatloc.mapping.losses import gaussian_window, ssim


def _kornia_ssim(x, y):
    return kornia.metrics.ssim(x.permute(2, 0, 1)[None], y.permute(2, 0, 1)[None], 11).mean()


@pytest.mark.parametrize("shape", [(24, 31, 3), (64, 48, 3), (17, 40, 1)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_ssim_matches_kornia_value_and_gradients(shape, dtype):
    g = torch.Generator().manual_seed(sum(shape))
    y = torch.rand(shape, generator=g, dtype=dtype)
    x0 = (y + 0.2 * torch.randn(shape, generator=g, dtype=dtype)).clamp(0, 1)
    grads = []
    values = []
    for fn in (ssim, _kornia_ssim):
        x = x0.clone().requires_grad_(True)
        yy = y.clone().requires_grad_(True)
        v = fn(x, yy)
        v.backward()
        values.append(v.detach())
        grads.append((x.grad, yy.grad))
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    assert 0.1 < float(values[1]) < 0.99
    assert torch.allclose(values[0], values[1], atol=tol, rtol=0)
    scale = float(grads[1][0].abs().max())
    for a, b in zip(grads[0], grads[1]):
        assert torch.allclose(a, b, atol=tol * scale * 10, rtol=0)


def test_ssim_of_identical_images_is_one_and_drops_with_noise():
    y = torch.rand(32, 32, 3, generator=torch.Generator().manual_seed(1))
    assert float(ssim(y, y)) == pytest.approx(1.0, abs=1e-6)
    noisy = (y + 0.3 * torch.randn(32, 32, 3, generator=torch.Generator().manual_seed(2))).clamp(0, 1)
    assert float(ssim(noisy, y)) < 0.9


def test_gaussian_window_is_kornias():
    ref = kornia.filters.get_gaussian_kernel1d(11, 1.5).reshape(-1)
    assert torch.allclose(gaussian_window(11, 1.5), ref, atol=1e-7)


def test_ssim_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="one shape"):
        ssim(torch.zeros(16, 16, 3), torch.zeros(16, 17, 3))
