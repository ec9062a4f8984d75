"""docs/benchmarks.md is made from the benches' results: every figure a bench returned is on the
page under its bench, with the date, the machine and whether its targets were met."""

from __future__ import annotations

import datetime

from ops.bench import BENCHMARKS, docs


def test_the_page_holds_every_figure_of_every_bench():
    results = {
        "estop": {"baseline_estop_frame_wire_ms": 17.7, "lab_every_p99_ms": 58.2, "targets_met": True},
        "bus": {"bare_p99_ms": 0.6, "bus_p99_ms": 0.7, "per_phase": {"a": 1, "b": [1, 2]}, "targets_met": False},
        "tracker": {"rms_m": 0.036},
        "experiments": {"targets_met": {"line_settle_s": True, "realtime_factor": False},
                        "per_run": [{"seed": 1, "rms_m": 0.07}, {"seed": 2, "rms_m": None}]},
    }
    page = docs.render(results, {n: t for n, (_m, t) in BENCHMARKS.items()}, long=False, when=datetime.date(2026, 12, 17))
    assert "on 2026-12-17, on " in page and " cores" in page
    for name, result in results.items():
        assert f"## {name}" in page and BENCHMARKS[name][1] in page
        for key in result:
            assert f"| `{key}` |" in page or f"`{key}`:" in page
    assert "| [estop](#estop) |" in page and "| yes |" in page and "| **no** |" in page and "| — |" in page
    assert "| `per_phase` | a: 1; b: 1, 2 |" in page
    assert "| **no**: realtime_factor |" in page
    assert "| seed | rms_m |" in page and "| 2 | — |" in page
