"""A situation rule with ``when = "below"``: its hysteresis band, step by step (issue 51).

The rule is stated in ``sim.situations.Rule`` and in ``scenarios/situations.toml``'s header:
``below`` enters when the signal is under ``on`` and leaves when it is over ``off`` (off >= on),
the mirror image of ``above``; a NaN signal holds the rule's state. The expected labels below are
worked out by hand from that statement, not from the classifier.
"""

import math

from adaptive_mpc.sim.situations import SituationClassifier, WorldSituations


def _world(when: str, on: float, off: float) -> WorldSituations:
    return WorldSituations.model_validate({"default": "forward", "rules": [
        {"name": "final_approach", "signal": "goal_distance_m", "when": when, "on": on, "off": off}]})


def test_a_below_rule_enters_under_on_and_leaves_only_over_off():
    """on = 5 m, off = 6 m: inside the band (5 <= d < 6) the previous state holds; the thresholds
    are strict (d == on does not enter, d == off leaves)."""
    c = SituationClassifier(_world("below", on=5.0, off=6.0))
    steps = [  # (goal distance, the label by the rule)
        (10.0, "forward"),         # far out: inactive
        (5.5, "forward"),          # in the band, was inactive: stays inactive (an inverted band would enter)
        (5.0, "forward"),          # exactly on: not under it
        (4.9, "final_approach"),   # under on: enters
        (5.5, "final_approach"),   # in the band, was active: stays active
        (math.nan, "final_approach"),  # missing signal: holds
        (5.99, "final_approach"),  # still under off
        (6.0, "forward"),          # exactly off: no longer under it, leaves
        (5.5, "forward"),          # in the band again, now inactive: stays inactive
        (3.0, "final_approach"),
        (7.0, "forward"),
    ]
    labels = [c.update({"goal_distance_m": d}) for d, _ in steps]
    assert labels == [want for _, want in steps]


def test_a_below_rule_is_the_mirror_image_of_an_above_rule_on_the_negated_signal():
    """below(on, off) on d labels exactly as above(-on, -off) on -d, step by step."""
    below = SituationClassifier(_world("below", on=5.0, off=6.0))
    above = SituationClassifier(_world("above", on=-5.0, off=-6.0))
    seq = [8.0, 5.2, 4.0, 5.8, 6.3, 5.6, 4.99, 5.01, 6.01, 5.0]
    assert [below.update({"goal_distance_m": d}) for d in seq] == \
        [above.update({"goal_distance_m": -d}) for d in seq]
    # and it does switch both ways on this sequence (the comparison is not vacuous)
    below.reset()
    assert {below.update({"goal_distance_m": d}) for d in seq} == {"forward", "final_approach"}
