"""Phase groups: one vehicle each up to ten, then groups of up to thirty, at most ten groups."""

from __future__ import annotations

import itertools

import pytest

from fleet.mission.manager import MAX_PHASE_GROUPS, VEHICLES_PER_GROUP, phase_group_bounds


def sizes(vehicles: int) -> list[int]:
    return [b - a for a, b in itertools.pairwise(phase_group_bounds(vehicles))]


@pytest.mark.parametrize("vehicles", [1, 3, 6, MAX_PHASE_GROUPS])
def test_up_to_ten_vehicles_each_is_its_own_group(vehicles: int) -> None:
    assert sizes(vehicles) == [1] * vehicles


@pytest.mark.parametrize(("vehicles", "expected"), [
    (11, [11]), (30, [30]), (31, [15, 16]), (100, [25, 25, 25, 25]), (300, [30] * 10), (400, [40] * 10),
])
def test_past_ten_groups_of_up_to_thirty_and_at_most_ten(vehicles: int, expected: list[int]) -> None:
    assert sizes(vehicles) == expected


@pytest.mark.parametrize("vehicles", range(1, 700, 7))
def test_groups_cover_every_vehicle_once_in_order_as_even_as_they_go(vehicles: int) -> None:
    bounds = phase_group_bounds(vehicles)
    assert bounds[0] == 0 and bounds[-1] == vehicles and bounds == sorted(bounds)
    group_sizes = sizes(vehicles)
    assert max(group_sizes) - min(group_sizes) <= 1
    assert len(group_sizes) <= max(MAX_PHASE_GROUPS, 1)
    if vehicles > MAX_PHASE_GROUPS and vehicles <= MAX_PHASE_GROUPS * VEHICLES_PER_GROUP:
        assert max(group_sizes) <= VEHICLES_PER_GROUP


def test_no_vehicles_no_groups() -> None:
    assert sizes(0) == []
