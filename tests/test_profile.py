"""Profile: two presets of named switches, recorded whole, mistakes refused."""

from __future__ import annotations

import dataclasses

import pytest

from lowdim.profile import PRESETS, Profile, get_profile


def test_paper_is_the_default_and_the_presets_differ_at_every_switch():
    assert Profile() == Profile("paper") == get_profile(None) == get_profile("paper")
    paper, authors = Profile("paper").to_dict(), Profile("authors").to_dict()
    assert set(paper) == {"name", *PRESETS["paper"]} == {"name", *PRESETS["authors"]}
    same = [k for k in PRESETS["paper"] if paper[k] == authors[k]]
    assert same == [], f"switches that are not switches: {same}"
    assert authors["directions"] == 60 and paper["directions"] == 50
    assert authors["mesh_d0"] == 1e-6 and paper["mesh_d0"] == 1e-2


def test_a_keyword_overrides_one_switch_and_round_trips():
    ablation = Profile("paper", push_hold=True)
    assert ablation.push_hold and not Profile("paper").push_hold
    assert ablation.ars_step == "paper"
    assert Profile.from_dict(ablation.to_dict()) == ablation
    assert Profile.from_dict("authors") == Profile("authors")
    assert dataclasses.replace(Profile("authors"), env_version="v5").env_version == "v5"


def test_env_id_follows_the_env_version():
    assert Profile("paper").env_id("Walker2d") == "Walker2d"
    assert Profile("authors").env_id("Hopper") == "Hopper-v4"
    assert Profile("authors").env_id("Hopper-v5") == "Hopper-v4"
    assert Profile("paper").env_id("hopper-v4") == "Hopper-v4"


@pytest.mark.parametrize(
    "bad",
    [
        {"name": "mine"},
        {"name": "paper", "push_hold": 1},
        {"name": "paper", "env_version": "v3"},
        {"name": "paper", "directions": 0},
        {"name": "paper", "directions": True},
        {"name": "paper", "mesh_d0": -1.0},
        {"name": "paper", "warp": True},
        ["paper"],
        {"push_hold": True},
    ],
)
def test_bad_profiles_are_refused_with_a_message(bad):
    with pytest.raises(ValueError, match="profile"):
        Profile.from_dict(bad)
