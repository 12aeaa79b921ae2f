"""``gcs sweep``: the robustness map's bookkeeping, and one small real sweep."""

import json

import pytest

from gcs.sweep import SweepConfig, cell_label, margins, run_sweep


def _cell(d, l, c, rms):
    return dict(delay_ms=d, loss_pct=l, compensated=c, outcome="landed" if rms is not None else "crashed", rms_m=rms)


def test_margin_is_the_largest_delay_below_which_every_cell_stays_within_the_threshold():
    config = SweepConfig(delays_ms=(0, 20, 40, 60), losses_pct=(0, 30), compensation=(True, False), threshold_m=0.05)
    cells = [
        _cell(0, 0, True, 0.001), _cell(20, 0, True, 0.002), _cell(40, 0, True, 0.03), _cell(60, 0, True, 0.2),
        _cell(0, 30, True, 0.01), _cell(20, 30, True, None), _cell(40, 30, True, 0.01), _cell(60, 30, True, 0.01),
        _cell(0, 0, False, 0.001), _cell(20, 0, False, None), _cell(40, 0, False, None), _cell(60, 0, False, None),
        _cell(0, 30, False, 0.09), _cell(20, 30, False, None), _cell(40, 30, False, None), _cell(60, 30, False, None),
    ]
    m = margins(cells, config)
    assert m["with_compensation"] == {"0%": 40, "30%": 0}  # a crash at 20 ms ends the margin even if 40 ms flew
    assert m["without_compensation"] == {"0%": 0, "30%": None}


def test_a_cell_says_its_rms_or_how_its_flight_ended():
    assert cell_label("landed", 0.001234) == "0.12"
    assert cell_label("crashed", None) == "crash"
    assert cell_label("held", None) == "held"  # a lost PX4's flight ends in the autopilots' hold: no crash
    assert cell_label("error: vehicle 2 refused to arm", None) == "no set-up"


def test_a_small_sweep_in_parallel_gives_the_map_of_a_serial_one(tmp_path):
    """Two lockstep cells flown two at a time, then one after the other: the same outcomes, margins
    and RMS, bit for bit. Measured (3 s flights from rest, RMS over the whole flight, take-off included):
    0.3374 and 0.3254 m. The 0 ms cell (loss only) has repeated since the set-up's last setpoints took
    draws of their own (a CI run gave it 0.3374 against 0.3356 m before: docs/faults.md, "Lockstep with
    impairment"); the 20 ms cell since the plant reckons which tick a setpoint answers from the
    vehicle's last answer, and the ground controller times a delayed TIMESYNC answer at the next
    cycle's tick (before, parallel and serial 20 ms cells differed by 1.3e-2 relative in a CI run and
    by 5.5e-2 in a serial suite run, 2026-12-23; with the first change alone, by 2e-6)."""
    runs = {}
    for workers in (2, 1):
        config = SweepConfig(delays_ms=(0, 20), losses_pct=(10,), compensation=(True,), duration_s=3.0,
                             threshold_m=0.5, workers=workers, out=tmp_path / f"workers{workers}")
        runs[workers] = run_sweep(config)
    parallel, serial = runs[2], runs[1]
    assert (tmp_path / "workers2" / "robustness_map.png").stat().st_size > 10_000  # a rendered map, not an empty file
    saved = json.loads((tmp_path / "workers2" / "sweep.json").read_text())
    assert saved["cells"] == parallel["cells"]
    assert [c["outcome"] for c in parallel["cells"]] == [c["outcome"] for c in serial["cells"]] == ["landed"] * 2
    assert parallel["margins_ms"] == serial["margins_ms"] == {"with_compensation": {"10%": 20}}
    for a, b in zip(parallel["cells"], serial["cells"]):
        assert (a["delay_ms"], a["loss_pct"]) == (b["delay_ms"], b["loss_pct"])
        assert a["rms_m"] == b["rms_m"], (a, b)
        assert 0.1 < a["rms_m"] < 1.0, a  # 3x the measured 0.34 m above; a take-off that went nowhere below
    # Over the 20 ms link each way the ground controller measured the round trip it is: 40 ms, exactly
    # (the plant's ticks), in most of its exchanges (those of the set-up, in real time, are not).
    clocks = json.loads((tmp_path / "workers1" / "cells" / "d20_l10_comp" / "summary.json").read_text())["vehicle_clocks"]
    assert [c["round_trip_ms"]["p50"] for c in clocks.values()] == pytest.approx([40.0] * 3, abs=1e-6), clocks
