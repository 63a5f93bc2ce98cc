import numpy as np

from vihe.evaluation.prediction_sheet import PEAK_CONTRAST, overlay_heatmap


def _red_gain(rgb: np.ndarray, out: np.ndarray) -> np.ndarray:
    return out[..., 0].astype(float) - rgb[..., 0].astype(float)


def test_a_flat_heatmap_stays_faint_and_a_peak_is_full_red():
    rgb = np.full((48, 48, 3), 100, np.uint8)
    flat = np.full((48, 48), 1 / 48**2)
    faint = _red_gain(rgb, overlay_heatmap(rgb, flat))
    # a uniform heatmap is 1/PEAK_CONTRAST of full strength everywhere, not a red view
    full_gain = 255 * 0.6 - 100 * 0.6
    np.testing.assert_allclose(faint, full_gain / PEAK_CONTRAST, atol=1.0)

    peaked = np.full((48, 48), 1e-6)
    peaked[10, 20] = 1.0
    peaked /= peaked.sum()
    out = overlay_heatmap(rgb, peaked)
    assert abs(_red_gain(rgb, out)[10, 20] - full_gain) <= 1.0
    assert np.abs(_red_gain(rgb, out)[0, 0]) <= 1.0  # elsewhere untouched
