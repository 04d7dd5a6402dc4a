"""vpr.index.record: one image's features through the live log's file format, old names included."""

import numpy as np

from vpr.index.record import ExtractionFailure, ImageFeatures


def _record(with_learned=True, with_xfeat=True) -> ImageFeatures:
    rng = np.random.default_rng(0)
    return ImageFeatures(
        rng.random((5, 4), np.float32),
        rng.integers(0, 255, (5, 128), dtype=np.uint8),
        {"learned": rng.random(16, np.float32), "lite1": rng.random(4, np.float32)} if with_learned else {},
        (rng.random((3, 2), np.float32), rng.integers(-128, 127, (3, 64), dtype=np.int8))
        if with_xfeat
        else None,
        np.arange(5, dtype=np.int32),
        rng.random(8, np.float32),
    )


def test_arrays_round_trip_with_and_without_the_optional_descriptors():
    for learned in (True, False):
        for xfeat in (True, False):
            r = _record(learned, xfeat)
            back = ImageFeatures.from_arrays(r.to_arrays())
            for name in ("kpts", "desc", "words", "vlad"):
                np.testing.assert_array_equal(getattr(back, name), getattr(r, name))
            assert (back.learned is None) == (not learned) and (back.xfeat is None) == (not xfeat)
            if learned:  # every model kind, each under its stored name
                assert set(back.descriptors) == {"learned", "lite1"}
                np.testing.assert_array_equal(back.vector("learned"), r.learned)
                np.testing.assert_array_equal(back.vector("lite1"), r.descriptors["lite1"])


def test_the_learned_descriptor_is_stored_under_the_formats_first_name():
    """Additions logged before the rename (key `netvlad`) and after read the same way."""
    arrays = _record().to_arrays()
    assert "netvlad" in arrays and "learned" not in arrays
    np.testing.assert_array_equal(ImageFeatures.from_arrays(arrays).learned, arrays["netvlad"])


def test_a_failure_names_the_file_once():
    assert str(ExtractionFailure("a.jpg", "a.jpg: not an image")) == "a.jpg: not an image"
    assert str(ExtractionFailure("a.jpg", "truncated")) == "a.jpg: truncated"
