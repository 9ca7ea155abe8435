"""A payload far off the truth while its own covariance claims otherwise never passes (issue 15's property).

Every bundled scenario is replayed with a seed of its own here, as ``gse replay NAME --seed S --speed max`` does
(``replay.session.replay_scenario``: the simulated payload on one end of a UDP link, the station on the other, at
max speed), and its errors against the truth are computed over the whole run (``replay.truth_errors`` on its
``run.mcap`` from 0 s; the summary's ``truth`` starts at the scenario's ``[expect] after_s``): ``overconfident_s`` of
the onboard estimate is the longest stretch of consecutive estimates whose attitude error against the true
attitude exceeds both 2° and 5 × the filter's own 1σ (``√trace P_θθ`` of the covariance it reports). Whenever that
stretch is longer than 5 s, the verdict must not be ``pass``: the station has to have noticed. A filter that drifts
through an ACS outage and knows it (its covariance growing with its error) is behaving correctly and does not
count; one that is 100° off while claiming 1° does.

The seed here is 3, not the scenarios' own 1 and the 2 that tests/test_replay_scenarios.py checks the expected
outcomes with, so the property is tried on runs nobody has looked at; tests/test_replay_scenarios.py asserts the
same property (``assert_never_passes_far_off``) on its own UDP runs of seeds 1 and 2, which it has anyway, so every
bundled scenario is covered with three seeds. Only the property is asserted here, not each scenario's expectation
(a scenario's expected flags and latencies are stated for its tested seeds).

22 scenarios, 1,700 s of payload time: under a minute on one core of the development machine. Each case records
``overconfident_s`` and the verdict as test properties (``--junitxml``).
"""

from __future__ import annotations

import math
import tomllib

import pytest

from replay.scenario import bundled_scenarios, load_scenario, parse_scenario
from replay.session import replay_scenario
from replay.truth_errors import OVERCONFIDENT_DEG, OVERCONFIDENT_NSIGMA, truth_errors

SEEDS = (3,)
#: longer than this (s) far off and overconfident, the verdict must not be pass
LONGEST_S = 5.0


def test_the_rule_is_the_issues():
    """``overconfident_s`` counts what the property is about: error > 2° and > 5σ of the filter's own covariance."""
    assert (OVERCONFIDENT_DEG, OVERCONFIDENT_NSIGMA) == (2.0, 5.0)


def test_every_bundled_scenario_is_covered():
    assert len(bundled_scenarios()) >= 22  # the 13 of issue 5 and 14, the 9 gyro-fault scenarios of issue 15


def _run(scn, out, seed):
    """The replay of ``scn`` with ``seed`` at max speed over UDP, and its onboard truth over the whole run."""
    return onboard_truth(replay_scenario(scn, out, seed=seed, speed=math.inf, write_report=False), scn, seed)


def onboard_truth(res, scn, seed):
    """A replay's summary and its onboard errors against the truth over the whole run."""
    s = res.summary
    r = s["replay"]
    assert r["seed"] == seed and r["payload_error"] is None and r["stimulator_error"] is None, r
    assert not s["interrupted"]
    assert "error" not in s["truth"], s["truth"]
    truth = truth_errors(res.paths["mcap"], scn, seed, after_s=0.0)  # the whole run
    assert truth["overconfident_rule"] == {"deg": OVERCONFIDENT_DEG, "nsigma": OVERCONFIDENT_NSIGMA}
    assert truth["onboard"]["estimates"] > 0, truth["onboard"]
    return s, truth["onboard"]


def test_the_property_sees_a_payload_that_is_off_and_sure_of_itself(tmp_path):
    """Not vacuous: ``onboard_bit_flip`` (q̂ turned by 180° at 30 s, its covariance untouched) with an empty
    ``fail_on`` passes while its onboard estimate is far off and overconfident for most of the remaining 30 s — the
    case the property fails."""
    data = tomllib.loads(load_scenario("onboard_bit_flip").path.read_text(encoding="utf-8"))
    data["monitor"] = {"fail_on": []}
    s, onb = _run(parse_scenario(data, "onboard_bit_flip, fail_on = []"), tmp_path / "run", 3)
    assert s["verdict"] == "pass"
    assert onb["overconfident_s"] > 20.0 and onb["attitude_error_deg"]["max"] > 90.0, onb


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("name", bundled_scenarios())
def test_far_off_and_overconfident_never_passes(tmp_path, record_property, name, seed):
    s, onb = _run(load_scenario(name), tmp_path / "run", seed)
    record_property("overconfident_s", onb["overconfident_s"])
    record_property("verdict", s["verdict"])
    record_property("flags", " ".join(sorted({f["name"] for f in s["flags"]})))
    assert_never_passes_far_off(name, seed, s, onb)


def assert_never_passes_far_off(name, seed, s, onb) -> None:
    """The property: more than ``LONGEST_S`` far off and overconfident, and the verdict is not pass."""
    if onb["overconfident_s"] > LONGEST_S:
        assert s["verdict"] != "pass", (
            f"{name} seed {seed}: the onboard attitude was > {OVERCONFIDENT_DEG:g}° and > {OVERCONFIDENT_NSIGMA:g}σ "
            f"off the truth for {onb['overconfident_s']:.1f} s (error max {onb['attitude_error_deg']['max']:.1f}° "
            f"at {onb['attitude_error_deg']['max_at_s']:.1f} s, its own 1σ there "
            f"{onb['attitude_sigma_deg']['at_max']:.2f}°) and the verdict is pass; flags "
            f"{sorted({f['name'] for f in s['flags']})}")
