"""results.json's numbers as the report writes them, and the initialisations' order."""

from __future__ import annotations

from pipeline.reporting import results


def test_formatting():
    assert results.fmt_interval({"mean": 0.5, "lo": 0.4, "hi": 0.6, "n": 3}) == "0.5000 ± 0.1000"
    assert results.fmt_interval({"mean": 0.5, "lo": None, "hi": None, "n": 1}) == "0.5000 (n=1)"
    assert results.fmt_interval({"mean": 0.5, "lo": 0.4, "hi": 0.6, "n": 3}, n_expected=3) == "0.5000 ± 0.1000"
    assert results.fmt_interval({"mean": -0.02, "lo": -0.03, "hi": -0.01, "n": 2}, sign=True) == "-0.0200 ± 0.0100"
    assert results.fmt_interval(None) == "—"
    assert results.order_inits({"random", "zeta", "maml"}) == ["maml", "random", "zeta"]
