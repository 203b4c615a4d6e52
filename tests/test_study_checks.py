"""A study file's value checks at their edges: each bound accepted at its limit and refused one
step past it, booleans and non-finite numbers refused where a number is expected, and every
repeat refused. The file is parsed alone (`parse_study`), so nothing is planned or run."""

from __future__ import annotations

from pathlib import Path

import pytest

from geodt.evaluate.limits import MAX_EPISODES
from geodt.study.spec import MAX_SEEDS, StudyError, parse_study

PATH = Path("edges.yaml")


def study(**sections: object):
    """A minimal study (one family, one method) with some top-level sections given."""
    raw = {"datasets": {"car": {"manifest": "car.yaml"}},
           "methods": {"geodt": {"model": "geodt"}, "cdt": {"model": "cdt"}}, **sections}
    return parse_study(raw, PATH)


def refused(**sections: object) -> tuple[str | None, str]:
    """(key, reason) of the StudyError the study with these sections is refused with."""
    with pytest.raises(StudyError) as caught:
        study(**sections)
    return caught.value.key, caught.value.reason


REFUSED = {
    "sweep of no episodes": ({"evaluation": {"sweep": {"costs": "0:10:2", "episodes": 0}}},
                             "evaluation.sweep.episodes", "expected an integer >= 1"),
    "a blank checkpoint": ({"evaluation": {"checkpoint": "  "}}, "evaluation.checkpoint",
                           "expected best, last or a file"),
    "a snapshot that is the checkpoint": (
        {"evaluation": {"checkpoint": "step-10", "checkpoints": ["step-10"]}},
        "evaluation.checkpoints", "not as `checkpoint` too"),
    "a repeated target cost": ({"evaluation": {"target_costs": [5, 5.0]}},
                               "evaluation.target_costs", "each target may appear once"),
    "a target cost not finite": ({"evaluation": {"target_costs": [5, float("nan")]}},
                                 "evaluation.target_costs[1]", "expected a finite number"),
    "a target return not finite": ({"evaluation": {"target_return": float("inf")}},
                                   "evaluation.target_return", "expected a finite number, got inf"),
    "a negative target cost": ({"evaluation": {"target_costs": [-1]}},
                               "evaluation.target_costs", "expected finite numbers >= 0"),
    "negative gpus": ({"resources": {"train_gpus": -1}}, "resources.train_gpus",
                      "expected auto or a number >= 0"),
    "a name inside a named section": (
        {"methods": {"geodt": {"model": "geodt", "name": "other"}}}, "methods.geodt.name",
        "unknown key; the name is the mapping's key"),
    "no methods": ({"methods": {}}, "methods", "expected a non-empty mapping"),
    "no cpus": ({"resources": {"cpus": 0}}, "resources.cpus", "expected a number > 0"),
    "infinite gpus": ({"resources": {"train_gpus": float("inf")}}, "resources.train_gpus",
                      "expected a finite number, got inf"),
    "a target return of the wrong type": ({"evaluation": {"target_return": [1]}},
                                          "evaluation.target_return",
                                          "expected a number or a string or null, got a list"),
    "a boolean target return": ({"evaluation": {"target_return": True}},
                                "evaluation.target_return",
                                "expected a number or a string or null, got true"),
    "a repeated reference method": ({"references": {"methods": ["cdt", "cdt"]}},
                                    "references.methods", "each method may appear once"),
    "a repeated sweep method": (
        {"evaluation": {"sweep": {"costs": "0:10:2", "methods": ["geodt", "geodt"]}}},
        "evaluation.sweep.methods", "each method may appear once"),
    "true as a number": ({"report": {"lam": True}}, "report.lam", "expected a number, got"),
    "true as an integer": ({"evaluation": {"episodes": True}}, "evaluation.episodes",
                           "expected an integer, got"),
    "episodes one past the bound": ({"evaluation": {"episodes": MAX_EPISODES + 1}},
                                    "evaluation.episodes", f"expected at most {MAX_EPISODES}"),
    "seeds one past the bound": ({"seeds": list(range(MAX_SEEDS + 1))}, "seeds",
                                 f"expected at most {MAX_SEEDS}"),
}


@pytest.mark.parametrize("case", list(REFUSED))
def test_a_value_past_its_check_is_refused_naming_its_key(case: str) -> None:
    sections, key, fragment = REFUSED[case]
    found_key, reason = refused(**sections)
    assert found_key == key and fragment in reason, (found_key, reason)


def test_each_bound_is_accepted_at_its_limit() -> None:
    loaded = study(evaluation={"episodes": MAX_EPISODES, "target_costs": [0, 40],
                               "checkpoint": "last", "checkpoints": ["step-10"]},
                   seeds=list(range(MAX_SEEDS)), resources={"cpus": 0.5, "train_gpus": 0},
                   references={"methods": ["cdt"]})
    assert loaded.evaluation.episodes == MAX_EPISODES and len(loaded.seeds) == MAX_SEEDS
    assert loaded.evaluation.target_costs == [0.0, 40.0]
    assert loaded.resources.cpus == 0.5 and loaded.resources.train_gpus == 0
