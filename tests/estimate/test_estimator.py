"""The test-then-update estimator (sunlit.estimate.estimator) on the synthetic view: a known sky
and sun recovered, the test passing an unchanged frame and failing a changed one, the flight
envelope's statuses, and the record's columns."""

from dataclasses import replace

import numpy as np
import pytest

from sunlit.estimate import COLUMNS, SPEC_COLUMNS, Estimator, FrameEstimate
from sunlit.estimate.estimator import deviation
from sunlit.scene import EstimationOptions
from sunlit.validate import InputError


def _estimator(synthetic, **options):
    opts = replace(EstimationOptions(), **options)
    return Estimator(synthetic.view, synthetic.view.albedo, None, synthetic.tone, opts,
                     initial_ratio=synthetic.pd / synthetic.pa, seed=3)


def test_first_frame_recovers_the_sky_and_the_sun(synthetic):
    est = _estimator(synthetic)
    rec = est.process(synthetic.frame(), synthetic.sun)
    assert isinstance(rec, FrameEstimate) and rec.status == "ok" and rec.updated == "both" and rec.sun_update
    np.testing.assert_allclose(rec.ambient, synthetic.pa, rtol=0.01)   # 8-bit codes: ~0.5 % per sample
    np.testing.assert_allclose(rec.direct, synthetic.pd, rtol=0.01)
    assert rec.samples_lit > 500 and rec.samples_shadow > 200 and rec.residual < 0.02


def test_an_unchanged_frame_passes_the_test_and_a_brighter_sun_does_not(synthetic):
    est = _estimator(synthetic)
    first = est.process(synthetic.frame(), synthetic.sun)
    again = est.process(synthetic.frame(), synthetic.sun)
    assert again.updated == "none" and not again.sun_update
    np.testing.assert_array_equal(again.ambient, first.ambient)
    assert abs(again.test_deviation_lit) < 0.02
    brighter = est.process(synthetic.frame(pd=1.2 * synthetic.pd), synthetic.sun)
    assert brighter.updated == "both" and brighter.test_deviation_lit > 0.1
    np.testing.assert_allclose(brighter.direct, 1.2 * synthetic.pd, rtol=0.015)


def test_known_exposure_is_taken_out_and_put_back(synthetic):
    est = _estimator(synthetic)
    est.process(synthetic.frame(), synthetic.sun)
    rec = est.process(synthetic.frame(pa=2 * synthetic.pa, pd=2 * synthetic.pd), synthetic.sun, exposure_stops=1.0)
    assert rec.updated == "none"                                # the same light at twice the exposure
    np.testing.assert_allclose(rec.ambient, 2 * synthetic.pa, rtol=0.01)


def test_flight_envelope_statuses(synthetic):
    est = _estimator(synthetic)
    est.process(synthetic.frame(), synthetic.sun)
    last = est.state.ambient.copy()
    white = est.process(np.ones_like(synthetic.frame()), synthetic.sun)
    assert white.status == "over-exposed" and white.advice and white.updated == "none"
    unreadable = est.process(None, synthetic.sun, error="0003.png: truncated")
    assert unreadable.status == "unreadable" and "0003.png" in unreadable.advice and unreadable.samples is None
    np.testing.assert_array_equal(est.state.ambient, last)
    few = _estimator(synthetic, accept_min=5000).process(synthetic.frame(), synthetic.sun)
    assert few.status == "too-few-samples" and np.isnan(few.ambient).all()


def test_sun_below_the_horizon_estimates_the_sky_alone(synthetic):
    from synthetic_view import _terms

    from sunlit.lighting import SunState

    night_sun = np.array([0.0, 0.6, -0.8])
    sun = SunState(night_sun, np.zeros((1, 3)), {"camera": _terms(night_sun)})
    rec = _estimator(synthetic).process(synthetic.frame(pd=np.zeros(3)), sun)
    assert rec.status == "sun-below-horizon" and rec.updated == "ambient"
    np.testing.assert_allclose(rec.ambient, synthetic.pa, rtol=0.01)
    np.testing.assert_allclose(rec.direct, 0.0)


def test_deviation_is_the_largest_channels_median_relative_error():
    pred = np.ones((5, 3))
    linear = pred * np.array([[1.1], [1.2], [0.9], [1.1], [5.0]]) * np.array([1.0, 1.0, 0.5])
    # channel 0: median of (0.1, 0.2, -0.1, 0.1, 4) = 0.1; channel 2: median of halves - 1 = -0.45
    assert deviation(linear, pred) == pytest.approx(0.45)
    assert np.isnan(deviation(np.full((3, 3), np.nan), pred[:3]))


def test_the_record_defines_the_estimate_files_columns(synthetic):
    from datetime import datetime, timezone
    from types import SimpleNamespace

    rec = _estimator(synthetic).process(synthetic.frame(), synthetic.sun)
    row = rec.row(SimpleNamespace(index=4, time=datetime(2005, 5, 27, 14, tzinfo=timezone.utc)), synthetic.sun.sun_dir)
    assert list(row) == COLUMNS and COLUMNS[:len(SPEC_COLUMNS)] == SPEC_COLUMNS
    assert row["frame"] == 4 and row["time"] == "2005-05-27T14:00:00+00:00" and row["status"] == "ok"
    assert row["sun_elevation_deg"] == pytest.approx(40.0) and row["sun_azimuth_deg"] == pytest.approx(180.0)
    assert row["ambient_g"] == rec.ambient[1] and row["exposure_stops"] is None   # not the estimator's to set


def test_estimates_file_with_a_last_line_cut_short_reads_the_rest(tmp_path):
    """A run killed while writing a row leaves half a line: --resume reads the rows before it."""
    import json

    from sunlit.estimate.record import read_estimates

    good = {"frame": 0, "time": "2005-05-27T13:00:00+02:00", "ambient_r": 0.1, "residual": None}
    (tmp_path / "estimates.jsonl").write_text(json.dumps(good) + "\n" + '{"frame": 1, "ti')
    rows = read_estimates(tmp_path)
    assert len(rows) == 1 and rows[0]["frame"] == 0 and np.isnan(rows[0]["residual"])
    (tmp_path / "estimates.jsonl").write_text('{"frame": 1, "ti\n' + json.dumps(good) + "\n")
    with pytest.raises(InputError, match="line 1"):             # a damaged row in the middle is not skipped
        read_estimates(tmp_path)


def test_a_resumed_run_continues_from_the_last_row_with_a_light(synthetic):
    from sunlit.pipeline import _continue_from

    est = _estimator(synthetic)
    rows = [{f"{k}_{c}": v for k, v in (("ambient", 0.2), ("direct", 2.0)) for c in "rgb"},
            {f"{k}_{c}": np.nan for k in ("ambient", "direct") for c in "rgb"}]   # the last frame unreadable
    rows[0]["exposure_stops"] = 1.0
    _continue_from(est, rows)
    np.testing.assert_allclose(est.state.ambient, 0.1)        # in exposure-normalised units
    np.testing.assert_allclose(est.state.ratio, 10.0)
