"""data.oversample by turn and lane-change label as well as by speed (the embedded model's rare intents)."""

import pytest

from vega_hf.training.config import load_train_config
from vega_hf.training.data import oversample_repeats

ROWS = {"labels": [
    {"speed": "keep_speed", "turn": "left", "lane_change": "none"},
    {"speed": "stop", "turn": "straight", "lane_change": "right"},
    {"speed": "stop", "turn": "left", "lane_change": "none"},
    {"speed": "accelerate", "turn": "straight", "lane_change": "none"},
    None,  # a row without labels (NAVSIM rows before annotation) counts once
]}


def test_a_row_takes_the_largest_factor_of_the_labels_it_matches():
    factors = {"turn:left": 3, "lane_change:right": 4, "stop": 2}
    assert oversample_repeats(ROWS, factors) == [3, 4, 3, 1, 1]
    assert oversample_repeats(ROWS, {"stop": 2}) == [1, 2, 2, 1, 1]  # speed keys as before
    assert oversample_repeats(ROWS, {}) is None


@pytest.mark.parametrize("override, message", [
    ("data.oversample={turn:up: 2}", "data.oversample: keys must be one of"),
    ("data.oversample={left: 2}", "data.oversample: keys must be one of"),  # the axis must be named
    ("data.oversample={lane_change:left: 0}", r"data.oversample.lane_change:left must be an integer >= 1"),
])
def test_bad_keys_and_factors_are_refused_naming_the_field(override, message):
    with pytest.raises(ValueError, match=message):
        load_train_config(None, [override])


def test_the_axis_keys_load_from_a_recipe_override():
    cfg = load_train_config(None, ['data.oversample={"turn:left": 3, "lane_change:right": 2, stop: 2}'])
    assert cfg.data.oversample == {"turn:left": 3, "lane_change:right": 2, "stop": 2}
