"""Plots and figures: the estimates plot with its frame marker, sample points."""

import numpy as np


def test_estimates_plot_marks_the_current_frame_in_a_copy():
    from sunlit.report import EstimatesPlot

    rows = [{"frame": k, "status": "ok" if k != 3 else "no-lit-samples",
             **{f"ambient_{c}": 0.2 + 0.01 * k for c in "rgb"}, **{f"direct_{c}": 2.0 - 0.05 * k for c in "rgb"}}
            for k in range(10)]
    plot = EstimatesPlot(rows, width=400, height=360)
    plain = plot.image(None)
    assert plain.shape == (360, 400, 3) and plain.dtype == np.uint8
    columns = []
    for k in (0, 5, 9):
        img = plot.image(k)
        diff = np.any(img != plain, axis=(0, 2))
        cols = np.flatnonzero(diff)
        assert 0 < len(cols) <= 2                   # a thin line
        columns.append(cols.mean())
    assert columns[0] < columns[1] < columns[2]
    assert np.array_equal(plot.image(None), plain)  # the background is never drawn on
    assert abs((columns[1] - columns[0]) - (columns[2] - columns[1]) * 5 / 4) < 2


def test_draw_samples_colours_the_sample_pixels():
    from types import SimpleNamespace

    from sunlit.estimate import SAMPLE_AMBIENT, SAMPLE_DIRECT, SAMPLE_REJECTED
    from sunlit.report import SAMPLE_COLOURS, draw_samples

    img = np.zeros((20, 30, 3), np.uint8)
    samples = SimpleNamespace(pixels=np.array([0 * 30 + 0, 10 * 30 + 15, 19 * 30 + 29]),
                              kind=np.array([SAMPLE_DIRECT, SAMPLE_AMBIENT, SAMPLE_REJECTED], np.int8))
    out = draw_samples(img, samples, scale=2, radius=1)
    assert out.shape == (40, 60, 3) and not img.any()
    assert tuple(out[21, 31]) == SAMPLE_COLOURS[SAMPLE_AMBIENT]
    assert tuple(out[1, 1]) == SAMPLE_COLOURS[SAMPLE_DIRECT]
    assert tuple(out[39, 59]) == SAMPLE_COLOURS[SAMPLE_REJECTED]
    assert tuple(out[30, 10]) == (0, 0, 0)
