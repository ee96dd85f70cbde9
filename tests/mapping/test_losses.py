"""The fused SSIM of the training loss against kornia's reference implementation."""
import math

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


def _cpp_or_skip():
    from gsplatloc.compiled import cpp_status

    ok, why = cpp_status()
    if not ok:
        pytest.skip(why)


@pytest.mark.parametrize("shape", [(6, 7, 3), (24, 31, 3), (64, 48, 3), (17, 40, 1), (33, 12, 4)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_compiled_ssim_matches_kornia_value_and_gradient(cpu_target, shape, dtype):
    """The compiled SSIM (the training loss on CPU: y the target, no gradient) against
    kornia: value and d/dx, down to images just larger than the window's radius (every
    pixel then within the reflected border)."""
    _cpp_or_skip()
    g = torch.Generator().manual_seed(7 + sum(shape))
    y = torch.rand(shape, generator=g, dtype=dtype)
    x0 = (y + 0.2 * torch.randn(shape, generator=g, dtype=dtype)).clamp(0, 1)
    out = {}
    for name, fn in (("cpp", lambda a, b: ssim(a, b, backend="cpp")), ("kornia", _kornia_ssim)):
        x = x0.clone().requires_grad_(True)
        v = fn(x, y)
        v.backward()
        out[name] = (v.detach(), x.grad)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    assert torch.allclose(out["cpp"][0], out["kornia"][0], atol=tol, rtol=0)
    scale = float(out["kornia"][1].abs().max())
    assert scale > 0
    assert torch.allclose(out["cpp"][1], out["kornia"][1], atol=tol * scale * 10, rtol=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_compiled_ssim_is_the_same_for_any_thread_count(cpu_target, dtype):
    """The mean sums one partial per row, the rows in order; the gradient has no sum
    across threads: value and d/dx bit for bit the same for 1 to 4 threads."""
    g = torch.Generator().manual_seed(5)
    y = torch.rand(61, 83, 3, generator=g, dtype=dtype)
    x0 = (y + 0.2 * torch.randn(y.shape, generator=g, dtype=dtype)).clamp(0, 1)
    n = torch.get_num_threads()
    runs = []
    try:
        for threads in (1, 2, 3, 4):
            torch.set_num_threads(threads)
            x = x0.clone().requires_grad_(True)
            v = ssim(x, y, backend="cpp")
            v.backward()
            runs.append((v.detach(), x.grad))
    finally:
        torch.set_num_threads(n)
    for v, grad in runs[1:]:
        assert torch.equal(v, runs[0][0]) and torch.equal(grad, runs[0][1])


def test_compiled_ssim_gradcheck():
    _cpp_or_skip()
    g = torch.Generator().manual_seed(3)
    y = torch.rand(9, 13, 2, generator=g, dtype=torch.float64)
    x = torch.rand(9, 13, 2, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a: ssim(a, y, backend="cpp"), (x,))


def test_ssim_backends_auto_and_checks():
    """auto: the compiled kernel for a CPU target without gradient (same value, bit for
    bit), PyTorch when the target needs a gradient; cpp refuses that case; images not
    larger than the window's radius are refused with a clear error."""
    _cpp_or_skip()
    g = torch.Generator().manual_seed(5)
    x, y = torch.rand(20, 30, 3, generator=g), torch.rand(20, 30, 3, generator=g)
    assert torch.equal(ssim(x, y), ssim(x, y, backend="cpp"))
    yy = y.clone().requires_grad_(True)
    assert torch.equal(ssim(x, yy), ssim(x, y, backend="torch"))
    with pytest.raises(ValueError, match="no gradient for y"):
        ssim(x, yy, backend="cpp")
    with pytest.raises(ValueError, match="larger than window"):
        ssim(torch.zeros(5, 30, 3), torch.zeros(5, 30, 3))
    with pytest.raises(ValueError, match="backend"):
        ssim(x, y, backend="numba")


def test_aligned_mse_factors_out_gain_and_bias_per_channel():
    from gsplatloc.mapping.losses import aligned_mse

    g = torch.Generator().manual_seed(0)
    render = torch.rand(5000, 3, generator=g)
    noise = 0.01 * torch.randn(5000, 3, generator=g)
    image = render * torch.tensor([1.3, 0.8, 1.1]) + torch.tensor([0.1, -0.05, 0.0]) + noise
    assert aligned_mse(render, image) == pytest.approx(float((noise - noise.mean(0)).pow(2).mean()), rel=0.02)
    assert float((render - image).pow(2).mean()) > 50 * aligned_mse(render, image)
    # no better than the plain error when the images already agree
    assert aligned_mse(render, render + noise) <= float(noise.pow(2).mean()) + 1e-12


def test_psnr_and_aligned_in_db():
    from gsplatloc.mapping.losses import psnr_and_aligned

    g = torch.Generator().manual_seed(1)
    render = torch.rand(4000, 3, generator=g)
    noise = 0.02 * torch.randn(4000, 3, generator=g)
    psnr, aligned = psnr_and_aligned(render, render + noise)
    assert psnr == pytest.approx(-10 * math.log10(float(noise.pow(2).mean())), abs=1e-6)
    assert aligned >= psnr - 1e-9  # a gain and bias fit never explains less
    # an exposure change costs the plain PSNR, not the aligned one
    psnr_e, aligned_e = psnr_and_aligned(render, 0.7 * render + 0.1 + noise)
    assert aligned_e == pytest.approx(aligned, abs=0.1)
    assert psnr_e < psnr - 5
    # identical images: capped, not infinite
    assert psnr_and_aligned(render, render) == (100.0, 100.0)
