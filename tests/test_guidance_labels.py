"""Guidance-schedule labels are exact (issue 34, item 6): two different schedules never share a label, and every
label parses back to its schedule."""

from __future__ import annotations

import random

import pytest

from gf.guidance.schedules import (ConstantGuidance, IntervalGuidance, LinearGuidance, guidance_label,
                                   parse_guidance)
from gf.sampling.time_grids import SwayGrid, parse_time_grid


@pytest.mark.parametrize("a, b", [
    (IntervalGuidance(2.0, 0.2, 0.8), IntervalGuidance(2.0000001, 0.2, 0.8)),
    (IntervalGuidance(2.0, 0.2, 0.8), IntervalGuidance(2.0, 0.2, 0.80000001)),
    (IntervalGuidance(2.0, 0.1 + 0.2, 0.8), IntervalGuidance(2.0, 0.3, 0.8)),  # 0.30000000000000004 is not 0.3
    (LinearGuidance(3.0, 1.0), LinearGuidance(3.0000004, 1.0)),
    (LinearGuidance(3.0, 1.0, 0.1, 0.9), LinearGuidance(3.0, 1.0, 0.1, 0.9000001)),
    (LinearGuidance(123456.7, 1.0), LinearGuidance(123456.8, 1.0)),
])
def test_different_schedules_have_different_labels(a, b):
    assert a != b
    assert guidance_label(a) != guidance_label(b)
    assert parse_guidance(guidance_label(a)) == a and parse_guidance(guidance_label(b)) == b


def test_labels_round_trip_exactly():
    rng = random.Random(0)
    for _ in range(300):
        lo, hi = sorted(rng.random() for _ in range(2))
        w = rng.uniform(-5, 10)
        for schedule in (IntervalGuidance(w, lo, hi), LinearGuidance(w, rng.uniform(0, 3)),
                         LinearGuidance(w, 1.0, lo, hi) if lo < hi else LinearGuidance(w, 1.0)):
            label = guidance_label(schedule)
            assert parse_guidance(label) == schedule, label
            assert str(schedule) == label
        assert parse_guidance(ConstantGuidance(w).spec) == w
        assert guidance_label(ConstantGuidance(w)) == w


@pytest.mark.parametrize("schedule, label", [
    (IntervalGuidance(2.0, 0.2, 0.8), "interval:2:0.2:0.8"),  # the labels of existing tables stay as they were
    (LinearGuidance(3.0, 1.0), "linear:3:1"),
    (LinearGuidance(3.0, 1.0, 0.1, 0.9), "linear:3:1:0.1:0.9"),
    (IntervalGuidance(1.5, 0.0, 1.0), "interval:1.5:0:1"),
    (IntervalGuidance(-0.0, 0.0, 1.0), "interval:0:0:1"),
    (IntervalGuidance(1e-07, 0.0, 1.0), "interval:1e-07:0:1"),
    (IntervalGuidance(2.0, 1 / 3, 0.5), "interval:2:0.3333333333333333:0.5"),
])
def test_labels_are_short_where_the_number_is(schedule, label):
    assert guidance_label(schedule) == label
    assert parse_guidance(label) == schedule


def test_sway_labels_are_exact():
    a, b = SwayGrid(-0.1234567890123456), SwayGrid(-0.1234567890123457)
    assert a != b and a.label != b.label
    assert parse_time_grid(a.label) == a and parse_time_grid(b.label) == b
    assert SwayGrid(-1.0).label == "sway:-1" and SwayGrid(0.25).label == "sway:0.25"
