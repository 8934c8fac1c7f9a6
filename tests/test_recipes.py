"""The options of bot_6_train.py, each declared once, and the recipes made of them.

tests/recipes_as_run.json holds the options each committed recipe's run ran with (its checkpoint's
options and schedules): a recipe must go on giving exactly those, whatever the defaults become and
however the recipes it starts from ("from") are written.
"""

import glob
import json
import os
import re

import pytest

import bot_6_train
import conftest
from training import options

ROOT = conftest.ROOT
RECIPES = sorted(glob.glob(os.path.join(ROOT, "recipes", "*.json")))
with open(os.path.join(ROOT, "tests", "recipes_as_run.json")) as f:
    AS_RUN = json.load(f)


def test_every_committed_recipe_is_one_whose_run_is_recorded():
    assert sorted(AS_RUN) == sorted(map(os.path.basename, RECIPES))


@pytest.mark.parametrize("path", RECIPES, ids=os.path.basename)
def test_a_recipe_gives_the_options_its_run_ran_with(path):
    args = bot_6_train.parse_args(["--recipe", path])
    ran = AS_RUN[os.path.basename(path)]
    assert options.run_options(args) == ran["options"]
    assert args.schedules == ran["schedules"]


@pytest.mark.parametrize("path", RECIPES, ids=os.path.basename)
def test_a_recipe_names_every_option_or_the_recipe_it_starts_from(path):
    """A recipe without "from" lists every option a run keeps, so that no default decides its run;
    one with "from" lists only what it changes."""
    with open(path) as f:
        recipe = json.load(f)
    if "from" not in recipe:
        assert set(recipe["options"]) == set(options.RUN_OPTIONS)
        return
    base = bot_6_train.parse_args(["--recipe", os.path.join(ROOT, "recipes", recipe["from"])])
    for key, value in recipe["options"].items():
        if key in options.SCHEDULED:
            assert (value if isinstance(value, list) else [[0, value]]) != base.schedules[key], key
        else:
            assert value != getattr(base, key), key


def test_a_recipe_starts_from_another_and_changes_only_what_it_lists(tmp_path):
    (tmp_path / "base.json").write_text(json.dumps({"about": "x", "options": {"gamma": 0.9, "n_step": 5,
                                                                               "learning_rate": [[0, 1e-3], [100, 1e-4]]}}))
    (tmp_path / "mine.json").write_text(json.dumps({"about": "y", "from": "base.json", "options": {"n_step": 2}}))
    args = bot_6_train.parse_args(["--recipe", str(tmp_path / "mine.json")])
    assert (args.gamma, args.n_step) == (0.9, 2)
    assert args.schedules["learning_rate"] == [[0, 1e-3], [100, 1e-4]]
    assert bot_6_train.parse_args(["--recipe", str(tmp_path / "mine.json"), "--n-step", "7"]).n_step == 7


@pytest.mark.parametrize("start,message", [
    ('"mine.json"', "starts from this recipe itself"), ('"loop.json"', "starts from this recipe itself"),
    ('"missing.json"', "missing.json: cannot be read"), ("5", '"from" names the recipe it starts from')])
def test_a_recipe_that_starts_from_nothing_readable_is_refused_in_one_line(tmp_path, capsys, start, message):
    (tmp_path / "loop.json").write_text('{"from": "mine.json", "options": {}}')
    (tmp_path / "mine.json").write_text('{"from": %s, "options": {"gamma": 0.9}}' % start)
    with pytest.raises(SystemExit) as stop:
        bot_6_train.main(["--recipe", str(tmp_path / "mine.json"), "--out", str(tmp_path / "run")])
    assert stop.value.code != 0
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and message in error
    assert not (tmp_path / "run").exists()


def test_each_option_is_declared_once_and_makes_the_parser_the_checkpoint_and_the_recipes():
    declared = [option.name for option in options.declared()]
    assert len(declared) == len(set(declared))
    parser = options.build_parser(bot_6_train)
    assert {a.dest for a in parser._actions} - {"help"} == set(declared)
    by_kind = {kind: {o.name for o in options.declared() if o.kind == kind} for kind in options.KINDS}
    assert set(options.RUN_OPTIONS) == by_kind["fixed"] | by_kind["adjustable"] | by_kind["scheduled"]
    assert set(options.FIXED) == by_kind["fixed"] and set(options.ADJUSTABLE) == by_kind["adjustable"]
    assert set(options.SCHEDULED) == by_kind["scheduled"]
    assert {"head", "torso", "num_envs", "buffer_size", "seed", "env"} <= by_kind["fixed"]
    assert {"out", "threads", "resume"} <= by_kind["command"] and not by_kind["command"] & set(options.RUN_OPTIONS)
    # a declared default is what the parser gives, and what a checkpoint keeps
    args = bot_6_train.parse_args([])
    for option in bot_6_train.HYPERPARAMETERS:
        if option.kind != "scheduled" and option.name != "model_name":
            assert getattr(args, option.name) == option.default, option.name
    assert args.schedules["learning_rate"] == [[0, 1e-4], [3_500_000, 2.5e-5]]


def test_the_options_table_in_the_docs_is_made_from_the_declarations():
    """docs/training.md's table is `python -m training.options`: run it and paste after a change."""
    with open(os.path.join(ROOT, "docs", "training.md")) as f:
        text = f.read()
    found = re.search(r"<!-- options table: begin -->\n(.*?)<!-- options table: end -->", text, re.S)
    assert found, "docs/training.md has no options table between its markers"
    assert found.group(1) == options.markdown_table()
    for option in options.declared():
        assert f"`{option.flag}`" in found.group(1)
