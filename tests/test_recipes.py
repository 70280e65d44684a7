"""sb3_repmt.common.recipes: the four named fine-tuning recipes and the algorithms' defaults."""

import dataclasses

import pytest

import sb3_repmt
from sb3_repmt import CTRLSAC, RepMTSAC
from sb3_repmt.common.recipes import DEFAULT_RECIPE, RECIPES, Recipe, get_recipe

# name: (freeze, awac_temperature)
EXPECTED = {
    "frozen_awac": (True, 0.1),
    "trained_awac": (False, 0.1),
    "frozen_sac": (True, None),
    "trained_sac": (False, None),
}


@pytest.mark.parametrize("name", list(EXPECTED))
def test_get_recipe_returns_each_recipe(name):
    recipe = get_recipe(name)
    assert isinstance(recipe, Recipe) and recipe is RECIPES[name]
    assert recipe.name == name
    assert (recipe.freeze, recipe.awac_temperature) == EXPECTED[name]
    assert recipe.summary and "\n" not in recipe.summary


def test_there_are_exactly_four_recipes():
    assert list(RECIPES) == list(EXPECTED)
    assert sb3_repmt.RECIPES is RECIPES  # the package exports the table


@pytest.mark.parametrize("bad", ["frozen", "Frozen_AWAC", "", None, 3, ["frozen_sac"]])
def test_an_unknown_name_is_a_value_error_listing_the_accepted_names(bad):
    with pytest.raises(ValueError, match="unknown fine-tuning recipe") as error:
        get_recipe(bad)
    message = str(error.value)
    assert repr(bad) in message
    assert all(repr(name) in message for name in EXPECTED)


def test_the_algorithms_default_recipes():
    assert RepMTSAC.default_recipe == "frozen_awac"
    assert CTRLSAC.default_recipe == "frozen_sac"
    assert DEFAULT_RECIPE == "trained_sac"  # for models without their own (SB3's SAC, ...)
    for name in (RepMTSAC.default_recipe, CTRLSAC.default_recipe, DEFAULT_RECIPE):
        assert name in RECIPES


@pytest.mark.parametrize("name", list(EXPECTED))
def test_needs_representation(name):
    """A frozen phi or the AWAC actor step needs RepMT-SAC or CTRL-SAC; only trained_sac suits
    a model without a representation."""
    freeze, awac_temperature = EXPECTED[name]
    assert get_recipe(name).needs_representation is (name != "trained_sac")
    assert get_recipe(name).needs_representation is (freeze or awac_temperature is not None)


def test_needs_representation_follows_the_fields():
    assert Recipe("x", freeze=True, awac_temperature=None, summary="").needs_representation
    assert Recipe("x", freeze=False, awac_temperature=0.5, summary="").needs_representation
    assert not Recipe("x", freeze=False, awac_temperature=None, summary="").needs_representation


def test_recipes_cannot_be_changed():
    with pytest.raises(dataclasses.FrozenInstanceError):
        get_recipe("frozen_awac").freeze = False  # type: ignore[misc]
