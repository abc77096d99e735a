"""The report's figures: error bars within what a metric can be."""

from __future__ import annotations

import numpy as np

from pipeline.reporting import figures


def test_error_bars_stop_at_what_the_metric_can_be():
    y = np.array([0.9, 0.1, 0.5])
    err = figures._yerr(y, np.array([0.6, -0.3, np.nan]), np.array([1.3, 0.4, np.nan]))
    np.testing.assert_allclose(err, [[0.3, 0.1, 0.0], [0.1, 0.3, 0.0]])
    assert figures._yerr(y, np.full(3, np.nan), np.full(3, np.nan)) is None  # one seed: no bars
