"""XFeat wrapper: agreement with the library's own detector, dense/sparse consistency."""
import numpy as np
import pytest
import torch
from skimage import data

from gsplatloc.errors import GsplatlocError
from gsplatloc.features import XFeatExtractor, image_to_tensor, sample_dense


@pytest.fixture(scope="module")
def extractor():
    return XFeatExtractor("cpu")


@pytest.fixture(scope="module")
def photo():
    return image_to_tensor(data.astronaut()[:500, :470])  # 470x500: not multiples of 32


def test_dense_shape_and_norm(extractor, photo):
    d = extractor.dense(torch.stack([photo, photo.flip(-1)]))
    assert d.shape == (2, 64, 480 // 8, 448 // 8)
    assert torch.allclose(d.norm(dim=1), torch.ones(()), atol=1e-4)


def test_descriptors_sampled_from_dense_equal_sparse(extractor, photo):
    M, kp = extractor.extract(photo, top_k=1000)
    assert len(kp) == 1000
    d = sample_dense(M, kp.keypoints[None], 470, 500)[0]
    cos = (d * kp.descriptors).sum(-1)
    assert cos.min() > 0.999


def test_matches_library_detector(extractor, photo):
    kp = extractor.keypoints(photo, top_k=500)
    ref = extractor._xf.detectAndCompute(photo[None], top_k=500)[0]
    s = torch.tensor([470 / 448, 500 / 480])
    # the library returns integer indices x scale; we return COLMAP coordinates
    expected = (ref["keypoints"] / s + 0.5) * s
    assert torch.allclose(kp.keypoints, expected, atol=1e-3)
    assert torch.allclose(kp.descriptors, ref["descriptors"], atol=1e-5)
    # keypoints lie inside the caller's image
    assert kp.keypoints[:, 0].max() < 470 and kp.keypoints[:, 1].max() < 500
    assert kp.keypoints.min() > 0


def test_keypoints_follow_image_content(extractor):
    """A shifted image gives keypoints shifted by the same amount (coordinates are the caller's)."""
    img = data.astronaut()[:256, :256]
    shifted = np.zeros_like(img)
    shifted[:, 32:] = img[:, :-32]
    a = extractor.keypoints(image_to_tensor(img), 300).keypoints
    b = extractor.keypoints(image_to_tensor(shifted), 300).keypoints
    d = torch.cdist(a[a[:, 0] < 200] + torch.tensor([32.0, 0.0]), b)
    assert (d.min(dim=1).values < 1.0).float().mean() > 0.6


def test_blank_image_has_no_keypoints(extractor):
    kp = extractor.keypoints(torch.full((3, 96, 128), 0.5), 1000)
    assert len(kp) == 0 and kp.descriptors.shape == (0, 64)


def test_too_small_image(extractor):
    with pytest.raises(GsplatlocError, match="too small"):
        extractor.dense(torch.rand(1, 3, 16, 64))


@pytest.mark.parametrize("call", ["image_to_tensor", "extract"])
def test_read_only_image_draws_no_warning(extractor, call, monkeypatch):
    """A read-only array (``np.asarray(Image.open(path))``) is copied before
    torch.from_numpy, which warns about non-writable arrays (once per process, so the
    test also checks what from_numpy receives)."""
    import warnings

    from_numpy = torch.from_numpy

    def writable_only(a):
        assert a.flags.writeable, "torch.from_numpy got a read-only array"
        return from_numpy(a)

    img = np.ascontiguousarray(data.astronaut()[:96, :128])
    img.setflags(write=False)
    monkeypatch.setattr(torch, "from_numpy", writable_only)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        if call == "image_to_tensor":
            t = image_to_tensor(img)
            assert torch.equal(t, image_to_tensor(img.copy()))
        else:
            extractor.extract(img, top_k=50)
    assert not img.flags.writeable
