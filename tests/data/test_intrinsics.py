"""One parser of ``fx,fy,cx,cy`` and one rule for it, for both of its callers: the CLI's
``--intrinsics`` (:func:`intrinsics_for_image`) and the service's ``intrinsics`` field."""
from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from gsplatloc.data.intrinsics import check_intrinsics, intrinsics_for_image, parse_intrinsics
from gsplatloc.errors import SceneError
from gsplatloc.serve.inputs import BadRequest, check_principal_point
from gsplatloc.serve.inputs import parse_intrinsics as parse_field
from helpers import one_line_error

W, H = 64, 48
GOOD = "50,51,31.5,23.5"
# text -> what the one-line error says (sizes known: the image is W x H)
BAD = {
    "50,51,31.5": "4 comma-separated numbers",
    "fx,fy,cx,cy": "numbers",
    "nan,51,31.5,23.5": "finite",
    "-50,51,31.5,23.5": "focal lengths must be positive",
    "50,0,31.5,23.5": "focal lengths must be positive",
    "50,51,0,23.5": "principal point must be positive",
    "50,51,-1,23.5": "principal point must be positive",
    "50,51,31.5,-2": "principal point must be positive",
    "50,51,64,23.5": "outside the 64x48 image",
    "50,51,31.5,900": "outside the 64x48 image",
}


@pytest.fixture()
def image(tmp_path):
    path = tmp_path / "q.png"
    Image.fromarray(np.zeros((H, W, 3), np.uint8)).save(path)
    return path


def test_parse_intrinsics_good():
    K = parse_intrinsics(" 50, 51 ,31.5 23.5 ", (W, H))
    np.testing.assert_array_equal(K, [[50, 0, 31.5], [0, 51, 23.5], [0, 0, 1]])
    assert K.dtype == np.float64
    np.testing.assert_array_equal(parse_intrinsics("50,51,900,23.5"), [[50, 0, 900], [0, 51, 23.5], [0, 0, 1]])


@pytest.mark.parametrize("text, why", BAD.items())
def test_cli_intrinsics_rule(image, text, why):
    with pytest.raises(SceneError) as e:
        intrinsics_for_image(image, text)
    one_line_error(e, "--intrinsics", why)


@pytest.mark.parametrize("text, why", BAD.items())
def test_service_intrinsics_rule(text, why):
    """The same rule and message: the text alone at parse time, the principal point
    against the uploaded image's size once it is decoded (as the service does)."""
    with pytest.raises(BadRequest) as e:
        check_principal_point(parse_field(text), W, H)
    assert e.value.status == 400
    one_line_error(e, "intrinsics", why)


def test_both_callers_accept_the_same_text(image):
    np.testing.assert_array_equal(intrinsics_for_image(image, GOOD), parse_field(GOOD))
    check_principal_point(parse_field(GOOD), W, H)
    check_intrinsics(parse_field(GOOD), (W, H))
    with pytest.raises(BadRequest, match="missing intrinsics"):
        parse_field("")
