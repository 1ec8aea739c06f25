"""pytest plugin of a coverage run (mutation/mutation.py --collect): each test's lines under its
node id, and each test's duration and tier in a JSON-lines file."""

import json
import os

import coverage
import pytest


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    cov = coverage.Coverage.current()
    if cov is not None:
        cov.switch_context(item.nodeid)
    yield
    if cov is not None:
        cov.switch_context("")


def pytest_runtest_logreport(report):
    if report.when == "teardown":
        return
    row = {"test": report.nodeid, "when": report.when, "seconds": report.duration}
    row.update(outcome=report.outcome, slow="slow" in report.keywords)
    with open(os.environ["UNIFLORAL_COVERAGE"] + ".tests.jsonl", "a") as f:
        f.write(json.dumps(row) + "\n")
