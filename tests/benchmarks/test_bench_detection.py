"""The detection benchmarks' profile option and scoring (benchmarks/detection.py, detection_sweep.py,
unseen_faults.py, bench_profiles.py): quick checks, not the benchmarks' runs."""

from __future__ import annotations

import random
import sys

import pytest
from conftest import REPO
from synthetic_trial import standing_recording

sys.path.insert(0, str(REPO / "benchmarks"))
import bench_profiles  # noqa: E402
import detection  # noqa: E402
import detection_sweep  # noqa: E402
import unseen_faults  # noqa: E402

from grf_audit.sim.faults import parse_fault  # noqa: E402
from grf_audit.sim.sensors import PROFILES, sensor_profile  # noqa: E402
from grf_audit.sim.simulate import write_trial  # noqa: E402


def test_profiles_are_named_once_each_in_order_and_default_to_ideal() -> None:
    assert bench_profiles.profiles_from_args(None) == ["ideal"]
    assert bench_profiles.profiles_from_args(["real,icub", "ideal", "icub"]) == ["real", "icub", "ideal"]
    with pytest.raises(ValueError, match="profiles are"):
        bench_profiles.profiles_from_args(["atlas"])


@pytest.mark.parametrize("profile", list(PROFILES))
def test_the_built_in_channels_are_those_the_simulator_lists(tmp_path, profile: str) -> None:
    """What the benchmarks avoid injecting on is what OUT.faults.json lists beside the injected fault."""
    injected = "ft_right.fz:bias:+50@1"
    res = write_trial(
        tmp_path / "t.mcap",
        standing_recording(1.0, seed=2),
        2,
        [parse_fault(injected)],
        profile=sensor_profile(profile),
    )
    own = [parse_fault(s) for s in bench_profiles.built_in_faults(res.faults_path, [injected])]
    assert {(f.sensor, f.channel) for f in own} == bench_profiles.built_in_channels(profile)
    k = dict(zip(("fx", "fy"), sensor_profile(profile).ft_crosstalk, strict=True))
    assert all(f.type == "crosstalk" and f.magnitude == pytest.approx(k[f.channel]) for f in own)


def test_a_profiles_own_fault_is_neither_a_hit_nor_a_false_alarm() -> None:
    own = ["ft_left.fx:crosstalk:-0.1@0"]
    # As today's verdict finds the icub profile's cross-talk: an Fx offset from the first single support.
    expected_finding = ("ft_left", "fx", "bias", 0.6, None, -110.0)
    hit = ("ft_left", "fy", "bias", 3.02, None, -24.0)
    false = ("ft_right", "tz", "gain", 0.6, None, 0.1)
    r = {"spec": "ft_left.fy:bias:-25@3", "found": [expected_finding, hit], "expected": own}
    s = detection.score([r])
    assert (s["recall"], s["precision"], s["type_accuracy"]) == (1.0, 1.0, 1.0)
    assert s["magnitude_error"] == pytest.approx(1 / 25)
    # Without the profile's list, the same finding is false.
    assert detection.score([{**r, "expected": []}])["precision"] == 0.5
    # A finding on another channel is false whatever the profile lists.
    assert detection.score([{**r, "found": [expected_finding, hit, false]}])["precision"] == 0.5
    healthy = {
        "name": "h",
        "spec": None,
        "found": [expected_finding, false],
        "expected": own,
        "duration": 10.0,
    }
    assert detection.healthy_false([healthy]) == ([("h", false)], 10.0)
    b = bench_profiles.built_in_summary([healthy])
    assert (b["faults"], b["found"], b["typed"], dict(b["found_as"])) == (1, 1, 0, {"bias": 1})


def test_crosstalk_is_typed_strictly_and_says_how_it_was_found() -> None:
    spec = "ft_left.fx:crosstalk:-0.1@3"
    as_bias = {"spec": spec, "found": [("ft_left", "fx", "bias", 3.4, None, -100.0)]}
    as_crosstalk = {"spec": spec, "found": [("ft_left", "fx", "crosstalk", 3.4, None, -0.11)]}
    missed = {"spec": spec, "found": [("ft_left", "fx", "crosstalk", 0.5, 2.5, -0.11)]}  # before the onset
    s = detection.score([as_bias, as_crosstalk, missed])
    assert s["recall"] == pytest.approx(2 / 3) and s["type_accuracy"] == 0.5
    assert dict(s["found_as"]) == {"bias": 1, "crosstalk": 1, "missed": 1}
    assert s["magnitude_error"] == pytest.approx(0.1)  # of the coefficient, from the typed finding only
    assert s["precision"] == pytest.approx(2 / 3)  # the finding before the onset is false


def test_events_avoid_the_channels_a_profile_has_faulted() -> None:
    taken = {f"{s}.{c}" for s, c in bench_profiles.built_in_channels("icub")}
    assert taken == {"ft_left.fx", "ft_right.fx"}
    ideal, icub = detection._cases(1, "ideal"), detection._cases(1, "icub")
    # On the ideal profile the suite is its catalogue, unmoved; on icub only the specs on a taken channel move,
    # to a free channel of the same sensor, keeping their seeds.
    assert [c[2] for c in ideal if c[2]] == [
        t.format(m=m, t0=detection.ONSETS[0], t1=detection.ONSETS[0] + 1.0)
        for t, ms in detection.SUITE
        for m in ms
    ]
    for (_, seed_a, a), (_, seed_b, b) in zip(ideal, icub, strict=True):
        assert seed_a == seed_b
        if a is None:
            continue
        fa, fb = parse_fault(a), parse_fault(b)
        assert (fb.sensor, fb.type, fb.magnitude) == (fa.sensor, fa.type, fa.magnitude)
        assert f"{fb.sensor}.{fb.channel}" not in taken
        assert fb.channel == fa.channel or f"{fa.sensor}.{fa.channel}" in taken
    for row in detection_sweep.LADDERS:
        assert not {e.target for e in detection_sweep._events(row, 24, "icub")} & taken
        assert detection_sweep._events(row, 24, "ideal") == detection_sweep._events(row, 24)


def test_crosstalk_specs_in_the_sweep_and_the_unseen_draws_parse_within_their_ranges() -> None:
    ev = detection_sweep._events("crosstalk", 8)
    for e in ev:
        f = parse_fault(detection_sweep._spec("crosstalk", 0.05, e, {}, {}))
        assert f.type == "crosstalk" and abs(f.magnitude or 0.0) == pytest.approx(0.05)
        assert f.channel in ("fx", "fy") and f.start_s == e.onset_s
    rnd = random.Random(5)
    lo, hi = unseen_faults.CROSSTALK_RANGE
    for _ in range(50):
        spec, sensor, ch, kind = unseen_faults.draw_crosstalk(rnd)
        f = parse_fault(spec)
        assert (f.sensor, f.channel, f.type) == (sensor, ch, kind) == (sensor, ch, "crosstalk")
        assert lo - 1e-3 <= abs(f.magnitude or 0.0) <= hi + 1e-3
        moved = unseen_faults.on_profile((spec, sensor, ch, kind), "icub")
        assert moved[2] != "fx" and parse_fault(moved[0]).channel == moved[2]


def test_a_whole_sensor_event_and_a_profiles_own_fault_do_not_take_each_others_findings() -> None:
    """A dropout of a sensor whose fx the profile has faulted: the fx finding is the profile's fault's, the
    sensor's ``all`` finding the dropout's."""
    own = ["ft_left.fx:crosstalk:-0.1@0"]
    on_fx = ("ft_left", "fx", "bias", 0.6, None, -110.0)
    gap = ("ft_left", "all", "dropout", 3.0, 4.0, 1.0)
    r = {"spec": "ft_left:dropout@3-4", "found": [on_fx], "expected": own}
    assert detection.score([r])["recall"] == 0.0
    s = detection.score([{**r, "found": [on_fx, gap]}])
    assert (s["recall"], s["precision"], s["magnitude_error"]) == (1.0, 1.0, 0.0)
    b = bench_profiles.built_in_summary([{**r, "found": [gap]}])
    assert (b["found"], dict(b["found_as"])) == (0, {"missed": 1})


def test_a_trial_runs_on_the_profile_it_names(tmp_path) -> None:
    """A short healthy trial of the suite on the icub profile: simulated with that profile's sensors (its
    cross-talk read back from OUT.faults.json as the trial's expected findings), audited, files removed."""
    pytest.importorskip("mujoco")
    r = detection._run_case(("healthy-0", 1000, None, 2.0, "centroidal", str(tmp_path), "icub"))
    k = sensor_profile("icub").ft_crosstalk[0]
    assert r["profile"] == "icub" and r["spec"] is None
    assert [parse_fault(s) for s in r["expected"]] == [
        parse_fault(f"{s}.fx:crosstalk:{k}@0") for s in ("ft_left", "ft_right")
    ]
    assert all(len(x) == 6 and isinstance(x[2], str) for x in r["found"] + r["naive"])
    assert not list(tmp_path.iterdir())
