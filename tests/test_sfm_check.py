"""vpr.sfm_check: a model checked against its photos, on generated walks (a right model, one whose
cameras collapse onto one centre, one with a wrong focal length, one without GPS)."""

import numpy as np

from vpr.sfm_check import check_model


def _walk(n: int = 20, step: float = 6.0, seed: int = 0):
    """A street walk: photo i at i * step metres east, its GPS off by ~2 m, each camera's model centre
    (already aligned onto the GPS) within ~1 m of the truth; EXIF focal 996 px, refined within 3%."""
    rng = np.random.default_rng(seed)
    truth = np.stack([np.arange(n) * step, np.zeros(n), np.zeros(n)], 1)
    gps = truth + rng.normal(0, 2.0, (n, 3)) * [1, 1, 0]
    centres = truth + rng.normal(0, 0.7, (n, 3))
    names = [f"{i:02d}.jpg" for i in range(n)]
    exif = np.full(n, 996.0)
    return names, centres, gps, exif * rng.uniform(0.97, 1.03, n), exif


def test_a_model_that_follows_the_walk_is_healthy():
    names, centres, gps, focal, exif = _walk()
    h = check_model(names, centres, gps, focal, exif)
    assert h.ok and h.problems == [] and h.collapsed == []
    assert h.gps_error_m["photos"] == 20 and h.gps_error_m["median"] < 4 and h.gps_error_m["max"] < 10
    assert 0.96 < h.focal_ratio["min"] <= h.focal_ratio["max"] < 1.04


def test_cameras_collapsed_onto_one_centre_are_reported_though_the_rest_is_fine():
    """Lund's failure: frames 02-12 share one centre in the model though their GPS walks 58 m."""
    names, centres, gps, focal, exif = _walk()
    centres[2:13] = centres[7] + np.random.default_rng(1).normal(0, 0.01, (11, 3))
    h = check_model(names, centres, gps, focal, exif)
    assert not h.ok
    assert h.collapsed == names[2:13]
    assert any(
        "11 photos share one camera centre (02.jpg, 03.jpg, 04.jpg, 05.jpg, ...)" in p for p in h.problems
    )
    assert h.gps_error_m["max"] > 25  # the ends of the collapsed stretch are ~30 m from their GPS


def test_a_focal_length_far_from_exif_is_reported_with_the_worst_photo():
    names, centres, gps, focal, exif = _walk()
    focal[[4, 9]] = [700.0, 601.0]  # Lund's per-photo focal lengths came out 601-860 px
    h = check_model(names, centres, gps, focal, exif)
    assert h.problems == [
        "2 photos' focal lengths are far from their EXIF ones (e.g. 09.jpg: 601 px, EXIF 996 px; beyond 1.25x)"
    ]
    assert h.focal_ratio["min"] == round(601 / 996, 3)


def test_gps_disagreement_after_alignment_is_reported_in_metres():
    names, centres, gps, focal, exif = _walk()
    centres[15] += [0, 40.0, 0]  # one camera misplaced by 40 m
    h = check_model(names, centres, gps, focal, exif)
    assert h.gps_error_m["max"] > 35 and h.gps_error_m["median"] < 4
    assert len(h.problems) == 1 and "max" in h.problems[0] and "(15.jpg)" in h.problems[0]


def test_without_gps_coinciding_centres_are_reported_relative_to_the_model_extent():
    names, centres, *_ = _walk()
    centres = centres / 6.0  # a model in its own units
    assert check_model(names, centres).ok  # no GPS, no EXIF: nothing to disagree with but itself
    centres[3:8] = centres[5]
    h = check_model(names, centres)
    assert h.collapsed == names[3:8] and h.gps_error_m is None and h.focal_ratio is None
    assert "5 photos share one camera centre" in h.problems[0] and "panorama" in h.problems[0]


def test_a_model_of_a_few_of_the_photos_is_not_called_healthy():
    names, centres, gps, focal, exif = _walk(4)
    h = check_model(names, centres, gps, focal, exif, photos=29)
    assert h.problems == ["the model holds only 4 of the 29 photos: the others did not register"]
    assert check_model(names, centres, gps, focal, exif, photos=8).ok


def _rotation(axis, angle):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(axis, float) / np.linalg.norm(axis) * angle).as_matrix()


def test_a_street_walk_model_is_aligned_onto_its_gps_outliers_and_roll_included():
    """A model of a straight walk in its own frame (scaled 1/16, turned, moved, two cameras misplaced):
    the similarity brings the others within their GPS noise, leaves the two out, and turns the cameras'
    up directions up, which the centres of a straight walk alone cannot (the roll about the street)."""
    from vpr.sfm_check import similarity_to_gps

    _, truth, gps, *_ = _walk(20)
    up = np.tile([0.0, 0.0, 1.0], (20, 1))
    r = _rotation([0.3, -1.0, 0.5], 2.0)
    model = (r @ (truth / 16.0).T).T + [5.0, -2.0, 1.0]
    model[[3, 11]] += [2.0, 1.0, 0.0]  # ~35 m off once scaled back
    scale, rot, shift, inliers = similarity_to_gps(model, (r @ up.T).T, gps)
    assert abs(scale - 16.0) < 0.8
    assert inliers.sum() == 18 and not inliers[[3, 11]].any()
    aligned = (scale * (rot @ model.T)).T + shift
    err = np.linalg.norm(aligned - gps, axis=1)[inliers]
    assert np.median(err) < 4.0
    assert np.allclose(rot @ r @ [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], atol=0.05)  # up is up
    assert similarity_to_gps(model[:2], up[:2], gps[:2]) is None


def test_focal_lengths_off_by_one_factor_in_a_model_that_follows_gps_are_a_note_not_a_problem():
    """Lund's phone writes a 35 mm equivalent that gives 996 px; its whole model (3.6 m from GPS) refines
    every photo to 724-793 px: one factor for all, so the EXIF value is the suspect, said as a note."""
    names, centres, gps, _, exif = _walk()
    focal = exif * np.linspace(0.73, 0.80, 20)
    h = check_model(names, centres, gps, focal, exif)
    assert (
        h.ok and len(h.notes) == 1 and "the EXIF focal length is the likelier one to be wrong" in h.notes[0]
    )
    assert not check_model(names, centres, None, focal, exif).ok  # without GPS nothing vouches for it
    centres[2:13] = centres[7]
    assert any("focal lengths are far" in p for p in check_model(names, centres, gps, focal, exif).problems)
