"""bench/tolerance_scores and bench/report/calibration: how a pixel mode's promise is scored, and
the predicted-against-measured variance on a real (tiny) render."""
import numpy as np
import pytest

from bench.tolerance_scores import pixel_q, pixel_q_from_spread, pixel_target

FLOOR = 0.1


def test_pixel_targets_follow_the_modes():
    ref = np.array([0.0, 0.05, 0.5, 2.0])
    assert pixel_target("pixel_absolute", 0.02, ref, FLOOR).tolist() == [0.02] * 4
    np.testing.assert_allclose(pixel_target("pixel_relative", 0.1, ref, FLOOR), [0.01, 0.01, 0.05, 0.2])
    with pytest.raises(ValueError, match="not a pixel mode"):
        pixel_target("image_relmse", 0.1, ref, FLOOR)


def test_errors_at_the_target_score_one_and_a_noisy_reference_only_blurs_the_reference_score():
    rng = np.random.default_rng(3)
    n, t = 20000, 0.1
    truth = rng.uniform(0.2, 2.0, n)
    sd = pixel_target("pixel_relative", t, truth, FLOOR)  # each pixel exactly at its promise
    images = truth + rng.normal(0, 1, (3, n)) * sd
    assert pixel_q("pixel_relative", t, images[0], truth, np.zeros(n), FLOOR) == pytest.approx(1.0, abs=0.03)
    # a reference with noise equal to the target's, subtracted: unbiased but noisier
    ref_sd = sd
    noisy_ref = truth + rng.normal(0, 1, n) * ref_sd
    q_ref = pixel_q("pixel_relative", t, images[0], noisy_ref, ref_sd ** 2, FLOOR)
    assert q_ref == pytest.approx(1.0, abs=0.1)
    # the spread never looks at the reference's values, only at its scale for the target
    assert pixel_q_from_spread("pixel_relative", t, images, truth, FLOOR) == pytest.approx(1.0, abs=0.04)
    # at half the promised error, q is a quarter
    half = truth + rng.normal(0, 1, (2, n)) * sd / 2
    assert pixel_q_from_spread("pixel_relative", t, half, truth, FLOOR) == pytest.approx(0.25, abs=0.02)


def test_the_mask_scores_only_the_sized_pixels():
    n = 1000
    ref = np.ones(n)
    img = ref.copy()
    img[:500] += 0.2  # error 2x the target in the first half, none in the rest
    sized = np.zeros(n, bool)
    sized[:500] = True
    assert pixel_q("pixel_absolute", 0.1, img, ref, np.zeros(n), FLOOR) == pytest.approx(2.0)
    assert pixel_q("pixel_absolute", 0.1, img, ref, np.zeros(n), FLOOR, sized) == pytest.approx(4.0)
    assert np.isnan(pixel_q("pixel_absolute", 0.1, img, ref, np.zeros(n), FLOOR, np.zeros(n, bool)))
    with pytest.raises(ValueError, match="at least 2"):
        pixel_q_from_spread("pixel_absolute", 0.1, img[None], ref, FLOOR)


def test_variance_calibration_on_a_real_render_finds_the_prediction_close():
    """The report's issue 3 item 2 figure on a 16 x 16 Cornell box: the plan's Var[F] against 128
    fresh samples per pixel at its rates (tests/renderer/test_prediction.py holds the tight bound)."""
    from bench.report import calibration, curves, scenes
    sc = scenes.load("cornell", size=(16, 16))
    res, _ = curves.tolerance_run(sc, "image_relmse", 2e-3, 7)
    ref = scenes.Reference(image=res.out.image, var=np.zeros_like(res.out.image), renderer="itself", seconds=0.0)
    v = calibration.variance_calibration(sc, res, ref, spp=128)
    assert v["pixels"] > 100 and 0.5 < v["sized_share"] <= 1.0
    assert 0.6 <= v["ratio_median"] <= 1.6 and 0.6 <= v["ratio_mean"] <= 1.6, v
    assert v["z2_sized"][0] == 0.0  # the image is its own reference here: no error
    assert sum(v["hist_counts"]) == v["pixels"]
    assert v["ratio_of_sums"] > 0 and 0.0 <= v["z2_rest_share"] < 1.0


def test_z2_adds_the_reference_noise_to_the_prediction():
    from bench.report.calibration import map_z2
    rng = np.random.default_rng(8)
    n = 200_000
    map2, ref_var = rng.uniform(0.5, 2.0, n), rng.uniform(0.0, 1.0, n)
    err = rng.normal(0, 1, n) * np.sqrt(map2 + ref_var)  # render error at the map's level plus the reference's
    assert np.mean(map_z2(err ** 2, map2, ref_var)) == pytest.approx(1.0, abs=0.01)
    assert np.mean(map_z2(err ** 2, 4 * map2, ref_var)) < 0.5  # a 2x conservative map reads low
    assert map_z2(np.array([0.0]), np.array([0.0]), np.array([0.0]))[0] == 0.0


def test_pixel_mode_calibration_scores_real_runs_on_the_sized_pixels():
    """Three seeds of a 16 x 16 Cornell box in pixel_absolute against a deliberately noisy reference:
    the spread-based q lands near 1, the reference-based one leaves the noisy pixels out."""
    from bench.report import calibration, scenes
    sc = scenes.load("cornell", size=(16, 16))
    tols = calibration.pixel_mode_tolerances(sc, [32], probe_spp=16)
    t = tols["pixel_absolute"][0]
    ref = scenes.cornell_file_reference()
    ref = scenes.downsample(ref, 16)
    c = calibration.pixel_mode_calibration(sc, ref, "pixel_absolute", t, seeds=3)
    assert c["seeds"] == 3 and 0.5 < c["sized_share"] <= 1.0
    assert 0.5 <= c["q_sized_spread"] <= 1.6, c
    assert np.isfinite(c["q_sized"]) and c["predicted_over_requested"] <= 1.0 + 1e-9
    noisy = scenes.Reference(ref.image, ref.var + (2 * t) ** 2, "noisy", 0.0)  # every pixel noisier than t
    c2 = calibration.pixel_mode_calibration(sc, noisy, "pixel_absolute", t, seeds=2)
    assert c2["noisy_ref_pixels"] > 0 and np.isnan(c2["q_sized"])  # nothing left to judge against it
