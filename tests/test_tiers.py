"""The suite's two tiers: `python -m pytest tests` runs the quick one, `--slow` the other, and
every test is in exactly one of them."""

import pytest

from conftest import COLLECTED, QUICK_LIMIT_S, REPO, over_limit, selected


def test_every_test_is_in_exactly_one_tier(request):
    """Over the whole suite as this run collected it (before any selection): each test is in the
    quick tier's selection or the slow tier's, never both and never neither, and no test file
    collects nothing (a module that fails to import, a file pytest does not pick up)."""
    config = request.config
    here = config.invocation_params.dir
    if any((here / arg).resolve() not in (REPO, REPO / "tests") for arg in config.args):
        pytest.skip("this run collected part of the suite")
    collected = config.stash[COLLECTED]
    files = {p.relative_to(REPO).as_posix() for p in (REPO / "tests").glob("test_*.py")}
    assert files == {test.split("::")[0] for test in collected}  # no file collects nothing
    quick, slow = selected(collected, "quick"), selected(collected, "slow")
    assert quick and slow and not quick & slow
    assert quick | slow == set(collected)
    learning = {t for t in collected if "_beats_" in t}
    assert learning and learning <= slow  # every learning test is slow


def test_the_guard_names_every_quick_test_over_its_limit():
    seconds = {"a": QUICK_LIMIT_S + 0.5, "b": QUICK_LIMIT_S, "c": 3 * QUICK_LIMIT_S, "d": 1.0}
    assert over_limit(seconds, QUICK_LIMIT_S) == [
        ("c", 3 * QUICK_LIMIT_S),
        ("a", QUICK_LIMIT_S + 0.5),
    ]
