"""The report generator's own logic (flowswarm_lab.report): the generated verdicts, the scenario
notes and the value formatting. The full report is `make report` (minutes), not a test."""

from __future__ import annotations

from flowswarm_lab.report import _bench_value, scenario_notes, verdicts


def _summary(values: dict[str, dict[str, float]]) -> dict:
    return {"summary": {"subsets": {"all": values}}}


def test_verdicts_state_where_flowswarm_loses_and_ignore_none():
    res = _summary(
        {
            "flowswarm": {"collision_rate": 0.003, "rms_jerk_median_mps3": 2.0},
            "flow": {"collision_rate": 0.01, "rms_jerk_median_mps3": 2.5},
            "orca": {"collision_rate": 0.0, "rms_jerk_median_mps3": 3.0},
            "none": {
                "collision_rate": 0.6,
                "rms_jerk_median_mps3": 0.0,
            },  # wins jerk by not avoiding
        }
    )
    text = verdicts(res)
    assert "| collision rate | orca | 0 | 0.003 | 0.01 |" in text
    assert "| RMS jerk, median (m/s^3) | flowswarm | 2 | 2 | 2.5 |" in text  # none is no candidate
    assert "flowswarm loses on: collision rate (orca 0 against 0.003)." in text


def test_verdicts_when_flowswarm_wins_everything():
    res = _summary({"flowswarm": {"collision_rate": 0.0}, "apf": {"collision_rate": 0.1}})
    assert "best or tied on every metric" in verdicts(res)


def test_scenario_notes_are_the_files_header_comment():
    notes = scenario_notes("paper_delta_obstacles")
    assert notes.startswith("Paper section III.C, Table 3")
    assert "#" not in notes and "name:" not in notes


def test_bench_values_are_shown_as_make_bench_prints_them():
    assert _bench_value({"value": 1.5e-5, "unit": "s"}) == "15.0 us"
    assert _bench_value({"value": 2.5e-3, "unit": "s"}) == "2.50 ms"
    assert _bench_value({"value": 3.0, "unit": "s"}) == "3.00 s"
    assert _bench_value({"value": 24.0, "unit": "x real time"}) == "24.0x"
    assert _bench_value({"value": None, "unit": "s"}) == "n/a"
