"""bench.inprint: the replayed state is the recorded print's, and comparing controllers
from it leaves it untouched."""

from __future__ import annotations

import argparse
import copy

import pytest

pytest.importorskip("numba")

from bench import methods
from bench.inprint import parse_gains, rest_of_print, state_at
from bench.plants import plant_config
from fcpd.loop.gains import Gains

CFG = plant_config("default", 0.3)


@pytest.fixture(scope="module")
def record() -> dict[str, object]:
    """Five windows of a real simulated print tuned by fcpd, as bench.peers records it."""
    return {"seed": 5, "windows": methods.run(methods.FcpdMethod(CFG, 5), CFG, 5, 5)}


def test_the_recorded_gains_continue_the_recorded_print(record: dict[str, object]) -> None:
    rows = record["windows"]
    assert isinstance(rows, list)
    lane = state_at(record, CFG, 3)
    again = rest_of_print(lane, Gains(*rows[3]["gains"]), 1)
    assert again == [pytest.approx(rows[3]["rmse_n"], rel=1e-9)]


def test_comparing_controllers_leaves_the_state_alone(record: dict[str, object]) -> None:
    lane = state_at(record, CFG, 2)
    first = rest_of_print(lane, Gains(20, 15, 10, 0), 2)
    rest_of_print(lane, Gains(45, 50, 90, 90), 2)
    assert rest_of_print(lane, Gains(20, 15, 10, 0), 2) == first


def test_a_record_of_another_print_is_refused(record: dict[str, object]) -> None:
    other = copy.deepcopy(record)
    rows = other["windows"]
    assert isinstance(rows, list)
    rows[1]["rmse_n"] *= 1.01
    with pytest.raises(ValueError, match="window 1"):
        state_at(other, CFG, 3)
    with pytest.raises(ValueError, match="--at"):
        state_at(record, CFG, 5)


def test_gains_are_four_numbers() -> None:
    assert parse_gains("25,50,8.8,1.8") == Gains(25, 50, 8.8, 1.8)
    for bad in ("25,50,8.8", "25,50,x,1"):
        with pytest.raises(argparse.ArgumentTypeError, match="gains"):
            parse_gains(bad)
