"""The mutation check (tests/mutate.py) cannot rot: every mutant still finds its source text."""

import mutate  # tests/mutate.py: tests/ is on the path
import pytest


@pytest.mark.parametrize("m", mutate.MUTANTS, ids=lambda m: m.name)
def test_every_mutant_applies_once_and_changes_the_source(m, tmp_path):
    mutate.copy_checkout([m.file], tmp_path)
    before = (tmp_path / m.file).read_text()
    assert mutate.apply(m, tmp_path) is None
    assert (tmp_path / m.file).read_text() != before


def test_a_mutant_whose_text_moved_is_reported(tmp_path):
    gone = mutate.Mutant("gone", "text that is not there", "man.py", (("no such line of code", "x"),))
    mutate.copy_checkout(["man.py"], tmp_path)
    assert "found 0 times" in mutate.apply(gone, tmp_path)


def test_mutant_names_are_unique():
    names = [m.name for m in mutate.MUTANTS]
    assert len(names) == len(set(names))
