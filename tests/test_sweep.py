"""``gcs sweep``: the robustness map's bookkeeping, and one small real sweep."""

import json

from gcs.sweep import SweepConfig, margins, run_sweep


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


def test_a_small_sweep_writes_its_map_and_cells(tmp_path):
    config = SweepConfig(delays_ms=(0, 20), losses_pct=(10,), compensation=(True,), duration_s=3.0, threshold_m=1.0,
                         workers=2, out=tmp_path)
    result = run_sweep(config)
    assert (tmp_path / "robustness_map.png").stat().st_size > 0
    saved = json.loads((tmp_path / "sweep.json").read_text())
    assert len(saved["cells"]) == 2 and all(c["outcome"] == "landed" for c in saved["cells"]), saved["cells"]
    assert saved["margins_ms"]["with_compensation"]["10%"] == 20
    assert result["cells"][0]["rms_m"] > 0
