"""Segmentation, region picking, image validation/decoding for automated suction."""

import cv2
import numpy as np
import pytest

from vertip.core.errors import InvalidInputError
from vertip.core.suction import Polygon, Seed, decode_image, iou, segment_blood, select_region
from vertip.core.suction.image import as_rgb_uint8
from vertip.core.suction.regions import polygon_self_intersects
from vertip.core.suction.scenes import make_scene, tissue_background


def test_scenes_are_deterministic_and_have_ground_truth():
    a, b = make_scene(5), make_scene(5)
    assert np.array_equal(a.image_rgb, b.image_rgb) and np.array_equal(a.mask_gt, b.mask_gt)
    assert a.image_rgb.shape == (480, 640, 3) and a.image_rgb.dtype == np.uint8
    assert 0.005 < a.mask_gt.mean() < 0.6
    assert not np.array_equal(make_scene(6).image_rgb, a.image_rgb)


@pytest.mark.parametrize("seed", [1, 4, 8])
def test_robust_segmentation_matches_ground_truth(seed):
    sc = make_scene(seed)
    assert iou(segment_blood(sc.image_rgb), sc.mask_gt) >= 0.9


def test_robust_beats_paper_with_a_field_stop():
    sc = make_scene(3, field_stop=True, instruments=1)
    robust = iou(segment_blood(sc.image_rgb, method="robust"), sc.mask_gt)
    paper = iou(segment_blood(sc.image_rgb, method="paper"), sc.mask_gt)
    assert robust > paper and robust >= 0.9


def test_paper_method_finds_a_plain_red_pool():
    img = np.full((120, 160, 3), (205, 125, 110), np.uint8)
    cv2.circle(img, (80, 60), 30, (130, 18, 20), -1)
    truth = np.zeros((120, 160), np.uint8)
    cv2.circle(truth, (80, 60), 30, 1, -1)
    m = segment_blood(img, method="paper")
    assert iou(m, truth.astype(bool)) > 0.8
    assert m.sum() >= truth.sum()  # the paper dilates


def test_unknown_method_is_refused():
    with pytest.raises(InvalidInputError, match="unknown segmentation method"):
        segment_blood(make_scene(0).image_rgb, method="magic")


@pytest.mark.parametrize(
    "bad, needle",
    [
        ("not an image", "numpy array"),
        (np.zeros((100, 100), np.uint8), "grayscale"),
        (np.zeros((4, 4, 3), np.uint8), "too small"),
        (np.zeros((50, 50, 3), np.int32), "dtype"),
        (np.full((50, 50, 3), 2.0), "float"),
        (np.full((50, 50, 3), np.nan), "NaN"),
        (np.zeros((0, 0, 3), np.uint8), "too small"),
    ],
)
def test_bad_images_raise_typed_errors(bad, needle):
    with pytest.raises(InvalidInputError, match=needle):
        as_rgb_uint8(bad)


def test_float_and_rgba_images_are_accepted():
    f = np.random.default_rng(0).random((20, 30, 4))
    out = as_rgb_uint8(f)
    assert out.shape == (20, 30, 3) and out.dtype == np.uint8


def test_decode_image_round_trip_and_errors():
    sc = make_scene(2)
    ok, png = cv2.imencode(".png", sc.image_rgb[:, :, ::-1])
    assert ok
    img = decode_image(png.tobytes())
    assert np.array_equal(img, sc.image_rgb)
    with pytest.raises(InvalidInputError, match="empty"):
        decode_image(b"")
    with pytest.raises(InvalidInputError, match="could not decode"):
        decode_image(b"hello, not an image at all")
    with pytest.raises(InvalidInputError, match="limit"):
        decode_image(png.tobytes(), max_bytes=100)
    with pytest.raises(InvalidInputError, match="px, limit"):
        decode_image(png.tobytes(), max_pixels=1000)
    with pytest.raises(InvalidInputError, match="bytes"):
        decode_image("a string")


def _two_blobs():
    m = np.zeros((100, 200), bool)
    m[20:50, 20:60] = True
    m[60:90, 120:180] = True
    return m


def test_seed_picks_its_component():
    m = _two_blobs()
    r = select_region(m, Seed(30, 30))
    assert r.sum() == 30 * 40 and not r[70, 150]


def test_seed_on_background_says_where_blood_is():
    with pytest.raises(InvalidInputError) as e:
        select_region(_two_blobs(), Seed(100, 10))
    msg = str(e.value)
    assert "background" in msg and "2 regions found" in msg and "nearest blood region at (" in msg


def test_seed_outside_image_and_no_blood():
    with pytest.raises(InvalidInputError, match="outside"):
        select_region(_two_blobs(), Seed(500, 10))
    with pytest.raises(InvalidInputError, match="no blood"):
        select_region(np.zeros((50, 50), bool), Seed(10, 10))
    with pytest.raises(InvalidInputError, match="no blood"):
        select_region(np.zeros((50, 50), bool), None)


def test_tissue_only_image_has_no_blood():
    m = segment_blood(tissue_background(3))
    assert m.mean() < 0.002
    with pytest.raises(InvalidInputError, match="no blood"):
        select_region(np.zeros_like(m), None)


def test_polygon_region_and_union():
    m = _two_blobs()
    poly = Polygon(((10, 10), (45, 10), (45, 55), (10, 55)))
    r = select_region(m, poly)
    assert r.sum() > 0 and not r[30, 50] and r[30, 30]
    both = select_region(m, [poly, Seed(150, 70)])
    assert both[70, 150] and both[30, 30] and not both[30, 55]


def test_self_intersecting_polygon_is_refused():
    bowtie = Polygon(((10, 10), (60, 60), (60, 10), (10, 60)))
    with pytest.raises(InvalidInputError, match="self-intersecting"):
        select_region(_two_blobs(), bowtie)
    assert polygon_self_intersects(np.array([(0, 0), (10, 0), (10, 10), (0, 10)])) is None
    assert polygon_self_intersects(np.array([(0, 0), (10, 10), (10, 0), (0, 10)])) is not None


def test_polygon_without_blood_and_degenerate_polygons():
    with pytest.raises(InvalidInputError, match="contains no blood"):
        select_region(_two_blobs(), Polygon(((100, 5), (110, 5), (110, 15))))
    with pytest.raises(InvalidInputError, match=">= 3"):
        select_region(_two_blobs(), Polygon(((1, 1), (2, 2))))
    with pytest.raises(InvalidInputError, match="degenerate|distinct"):
        select_region(_two_blobs(), Polygon(((1, 1), (2, 2), (3, 3))))


def test_mask_region_checks_shape():
    with pytest.raises(InvalidInputError, match="shape"):
        select_region(_two_blobs(), np.ones((10, 10), bool))
    with pytest.raises(InvalidInputError, match="must be Seed"):
        select_region(_two_blobs(), "everything")
