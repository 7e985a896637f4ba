"""Bracket merging and response recovery on brackets encoded from a known radiance image."""
import numpy as np
import pytest

from pipeline.acquisition import hdr, scenes
from pipeline.manifest import Bracket

EXPOSURES_8_STOPS = (1 / 16, 1.0, 16.0)


def well_exposed(truth, exposures, encoding="srgb_tx", curve=None):
    """Pixels that at least one bracket stores in the mid range (all channels in 0.1..0.9)."""
    good = np.zeros(truth.shape[:2], dtype=bool)
    for exposure in exposures:
        codes = scenes.encode_bracket(truth, exposure, encoding, curve=curve) / 255.0
        good |= ((codes > 0.1) & (codes < 0.9)).all(axis=2)
    return good


def relative_rmse(estimate, truth, mask):
    return float(np.sqrt(np.mean(((estimate[mask] - truth[mask]) / truth[mask]) ** 2)))


def write(tmp_path, truth, exposures, **kwargs):
    items = scenes.write_brackets(tmp_path, "shot", truth, exposures, **kwargs)
    return [Bracket(tmp_path / item["image"], item["exposure"]) for item in items]


def test_hat_weight_ignores_black_and_clipped():
    w = hdr.hat_weight(np.array([0.0, 0.02, 0.51, 0.99, 1.0]), 0.02, 1.0)
    assert w[0] == 0 and w[1] == 0 and w[-1] == 0
    assert w[2] == pytest.approx(1.0, abs=0.02) and 0 < w[3] < 0.05


def test_srgb_brackets_merge_to_truth(tmp_path):
    truth = scenes.hdr_test_image(128, 192)
    brackets = write(tmp_path, truth, EXPOSURES_8_STOPS)
    merged = hdr.merge_files(brackets, "srgb_tx", None, "lin_rec709")
    mask = well_exposed(truth, EXPOSURES_8_STOPS)
    assert mask.mean() > 0.95
    error = relative_rmse(merged.radiance, truth, mask)
    assert error < 0.02, error
    # A single bracket cannot cover 12 stops: the merge must be far better than the middle one.
    single = hdr.merge_files(brackets[1:2], "srgb_tx", None, "lin_rec709")
    assert relative_rmse(single.radiance, truth, mask) > 5 * error


def test_clipped_everywhere_is_flagged_and_bounded(tmp_path):
    truth = scenes.hdr_test_image(64, 64)
    truth[:8, :8] = 100.0  # above the clip level of the shortest bracket (1 / (1/16) = 16)
    merged = hdr.merge_files(write(tmp_path, truth, EXPOSURES_8_STOPS), "srgb_tx", None, "lin_rec709")
    assert merged.clipped[:8, :8].all() and merged.clipped.sum() == 64
    # The fallback is the shortest exposure's clipped value: a lower bound near 16.
    assert np.allclose(merged.radiance[:8, :8], 16.0, rtol=1e-3)


def test_acescg_working_space_matches_ocio(tmp_path):
    truth = scenes.hdr_test_image(64, 96)
    merged = hdr.merge_files(write(tmp_path, truth, EXPOSURES_8_STOPS), "srgb_tx", None, "acescg")
    from pipeline.imageio import convert_colour
    expected = convert_colour(truth, "lin_rec709", "acescg")
    mask = well_exposed(truth, EXPOSURES_8_STOPS)
    assert relative_rmse(merged.radiance, expected, mask) < 0.03


def unknown_curve(x):
    """A camera-like response that is not sRGB (shoulder plus gamma)."""
    return (x / (x + 0.25) * 1.25) ** (1 / 1.3)


@pytest.mark.parametrize("exposures, tolerance", [((1 / 16, 1 / 4, 1.0, 4.0, 16.0), 0.01),
                                                   (EXPOSURES_8_STOPS, 0.035)])
def test_recovered_response_merges_to_truth_up_to_scale(tmp_path, exposures, tolerance):
    # 4 stops between brackets leave a periodic response error that only smoothness constrains
    # (a perturbation of g with period ln 16 satisfies every data equation): looser tolerance.
    truth = scenes.hdr_test_image(128, 192)
    brackets = write(tmp_path, truth, exposures, curve=unknown_curve)
    samples = hdr.response_samples_from_files(brackets, 300, np.random.default_rng(0))
    response = hdr.recover_response([samples], smoothness=100.0)
    merged = hdr.merge_files(brackets, "unknown", None, "lin_rec709", response=response)
    mask = well_exposed(truth, exposures, curve=unknown_curve)
    scale = np.median(merged.radiance[mask] / truth[mask], axis=0)
    # One scale for all channels: the gauge g(mid) = 0 is the same per channel.
    assert np.ptp(scale) / scale.mean() < 0.01
    error = relative_rmse(merged.radiance / scale, truth, mask)
    assert error < tolerance, error
    # Assuming sRGB instead would be wrong by far more.
    wrong = hdr.merge_files(brackets, "srgb_tx", None, "lin_rec709")
    wrong_scale = np.median(wrong.radiance[mask] / truth[mask], axis=0)
    assert relative_rmse(wrong.radiance / wrong_scale, truth, mask) > 3 * error


def test_recovery_needs_two_exposures():
    codes = np.random.default_rng(0).random((2, 10, 3))
    with pytest.raises(hdr.HdrError, match="two different exposures"):
        hdr.recover_response([(codes, np.array([1.0, 1.0]))])


def test_size_mismatch_names_the_file(tmp_path):
    a = write(tmp_path, scenes.hdr_test_image(32, 32), (1.0,))
    (tmp_path / "b").mkdir()
    b = write(tmp_path / "b", scenes.hdr_test_image(32, 48), (4.0,))
    with pytest.raises(hdr.HdrError, match="shot_e0.png.*differs"):
        hdr.merge_files(a + b, "srgb_tx", None, "lin_rec709")
